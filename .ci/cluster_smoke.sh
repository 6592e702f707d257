#!/usr/bin/env bash
# The image as a dask cluster (docs/scale-out.md): a scheduler and two workers run from it
# with podman, a build from this checkout's client against them, and the table compared
# bitwise with the same config built here. Usage: .ci/cluster_smoke.sh IMAGE
set -euo pipefail
cd "$(dirname "$0")/.."
image=$1
port=$((20000 + RANDOM % 20000))
names=(sdp-scheduler-$port sdp-worker1-$port sdp-worker2-$port)
work=$(mktemp -d)
# As container-smoke runs podman here: runc on a hybrid cgroup host, the limits this process
# may set (no CAP_SYS_RESOURCE).
runtime=crun
if [[ -r /sys/fs/cgroup/unified/cgroup.controllers &&
      -n $(tr -d ' \n' </sys/fs/cgroup/unified/cgroup.controllers) ]]; then runtime=runc; fi
podman=(podman --runtime "$runtime")
if ! "${podman[@]}" image exists "$image"; then  # container-smoke's fallback storage
  podman=(podman --storage-driver vfs --root /var/lib/containers/storage-vfs
          --runroot /run/containers/storage-vfs --runtime "$runtime")
fi
run=("${podman[@]}" run -d --network host --no-healthcheck
     --ulimit "nofile=$(ulimit -Hn):$(ulimit -Hn)" --ulimit "nproc=32768:32768")
cleanup() {
  "${podman[@]}" rm -f "${names[@]}" >/dev/null 2>&1 || true
  rm -rf "$work"
}
trap cleanup EXIT

"${run[@]}" --name "${names[0]}" "$image" \
  dask scheduler --host 127.0.0.1 --port "$port" --no-dashboard >/dev/null
# one worker of one thread, one of two (two tasks' kernels at once: numba's layer must be safe)
threads=(1 2)
for i in 1 2; do
  "${run[@]}" --name "${names[$i]}" "$image" dask worker "tcp://127.0.0.1:$port" \
    --nthreads "${threads[$((i - 1))]}" --host 127.0.0.1 --no-dashboard >/dev/null
done
layer=$("${podman[@]}" run --rm --network none --ulimit "nofile=$(ulimit -Hn):$(ulimit -Hn)" \
  --ulimit "nproc=32768:32768" --no-healthcheck "$image" python -c \
  "import numba, numpy as np
@numba.njit(parallel=True)
def f(a):
    return a.sum()
f(np.ones(4)); print(numba.threading_layer())")
echo "numba's threading layer in the image: $layer"
[[ $layer == omp || $layer == tbb ]] || { echo "FAIL: not a thread-safe layer"; exit 1; }

# A test-sized config (the room's shape on a coarse grid), split among the workers.
sed -e 's/^x = \[0.2, 2.8, 41\]/x = [0.2, 2.8, 21]/' -e 's/^y = \[0.2, 1.8, 25\]/y = [0.2, 1.8, 13]/' \
  tables/room.toml >"$work/smoke.toml"
.venv/bin/python - "$work" "$port" <<'EOF'
import sys, time
from pathlib import Path

import distributed
import h5py

from solver.dp.build import build_table
from solver.dp.cluster import build_on_cluster
from solver.model.parse import load_config

work, port = Path(sys.argv[1]), sys.argv[2]
address = f"tcp://127.0.0.1:{port}"
deadline = time.monotonic() + 120
while True:
    try:
        with distributed.Client(address, timeout=5) as client:
            client.wait_for_workers(2, timeout=60)
            break
    except (OSError, TimeoutError):
        if time.monotonic() > deadline:
            raise SystemExit(f"FAIL: no scheduler with 2 workers at {address}")
        time.sleep(1)
cfg = load_config(work / "smoke.toml")
started = time.perf_counter()
build_on_cluster([(cfg, work / "cluster.h5")], address, 120, whole_below=0)
print(f"built on the image's workers in {time.perf_counter() - started:.1f} s")
build_table(cfg, work / "local.h5")
with h5py.File(work / "cluster.h5") as a, h5py.File(work / "local.h5") as b:
    same = all(a[n].attrs["sha256"] == b[n].attrs["sha256"] for n in a)
print("PASS: bitwise the local build" if same else "FAIL: the cluster's table differs")
sys.exit(0 if same else 1)
EOF
