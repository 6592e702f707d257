# A table build on a dask cluster made of the sphere-dp image (docs/scale-out.md):
# a scheduler, two workers and the client that writes the tables.
#
#   docker compose -f compose.cluster.yaml up -d                     # the scheduler, two workers
#   docker compose -f compose.cluster.yaml run --rm build            # default and room -> ./built
#   docker compose -f compose.cluster.yaml down
#
# On more machines, run `dask worker tcp://SCHEDULER:8786` from the same image on each one.
x-image: &image
  image: sphere-dp
  build: .
  healthcheck:
    disable: true  # the image's check is the service's /healthz

services:
  scheduler:
    <<: *image
    command: ["dask", "scheduler", "--port", "8786", "--no-dashboard"]
  worker-1: &worker
    <<: *image
    # one task per thread, each task's kernel on one core: threads = the cores it may use
    command: ["dask", "worker", "tcp://scheduler:8786", "--nthreads", "1", "--no-dashboard"]
    depends_on: [scheduler]
  worker-2: *worker
  build:
    <<: *image
    command: ["python", "-m", "solver", "build", "/srv/tables/default.toml",
              "/srv/tables/room.toml", "--out", "/built"]
    environment:
      SPHERE_DP_SCHEDULER: tcp://scheduler:8786
    user: root  # to write into the bind mount
    volumes:
      - ./built:/built
    depends_on: [worker-1, worker-2]
    profiles: [build]  # not started by `up`: run it
