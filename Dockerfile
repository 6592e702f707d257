# sphere-dp: the solver builds the default tables, the runtime stage serves them.
#   docker build -t sphere-dp .                         (tables built into the image)
#   docker build --build-arg BUILD_TABLES=0 -t sphere-dp .   (mount your own tables directory)
#   docker run -p 8000:8000 sphere-dp
#   docker run -p 8000:8000 -v "$PWD/tables:/srv/tables:ro" sphere-dp
# Mount a directory, not a single file, so an atomically replaced table stays visible.
# The image doubles as a dask worker (and scheduler) for builds on a cluster (docs/scale-out.md):
#   docker run --network host sphere-dp dask scheduler
#   docker run --network host sphere-dp dask worker tcp://SCHEDULER:8786

FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 NUMBA_CACHE_DIR=/var/cache/numba
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY solver ./solver
COPY app ./app
# pip and setuptools only install: not in the runtime stage's copy of the environment.
RUN pip install "./[cluster]" && pip uninstall --yes pip setuptools
COPY tables/*.toml /srv/tables/
# Run from the installed package, not from /src: numba files its cache under the source's path,
# and the runtime stage has only the installed one.
WORKDIR /srv
ARG BUILD_TABLES=1
# Build the tables and, on the core a backup leaves idle, compile the service's code (and the
# backup kernels, which a dask worker runs) into numba's cache, for the runtime stage.
RUN mkdir -p /var/cache/numba \
    && if [ "$BUILD_TABLES" = "1" ]; then python -m solver build /srv/tables/*.toml; fi \
    && python -c "from pathlib import Path; from app.registry import Registry; Registry.load(Path('/srv/tables')).close()" \
    && python -c "from solver.dp.backup import compile_kernels; from solver.model.parse import load_config; compile_kernels(load_config('/srv/tables/default.toml'))"

FROM python:3.11-slim AS runtime
# OpenMP, for numba's thread-safe threading layer: a dask worker's threads run kernels at once
# (solver/dp/cluster.py; without it numba falls back to a layer on which they must take turns).
# hadolint ignore=DL3008
RUN apt-get update && apt-get install -y --no-install-recommends libgomp1 \
    && apt-get clean && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin
ENV PATH=/opt/venv/bin:$PATH PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/var/cache/numba SPHERE_DP_TABLES_DIR=/srv/tables SPHERE_DP_HOST=0.0.0.0
RUN groupadd --system --gid 10001 sphere \
    && useradd --system --uid 10001 --gid 10001 --no-create-home sphere
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=10001:10001 /var/cache/numba /var/cache/numba
COPY --from=build /srv/tables /srv/tables
USER 10001:10001
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
CMD ["python", "-m", "app"]
