#!/usr/bin/env bash
# The paper preset on one GPU, in chunks that each end well inside a 10-minute call.
#
#   bash bench/gpu_paper.sh (--exp NAME | --task TASK) [--minutes M] [--workdir DIR]
#                           [--out DIR] [--preset paper] [--wheels DIR] [--site DIR]
#
# One call runs one chunk: `diffdef experiment --preset paper --time_limit M` for NAME, or for
# each experiment of TASK's sweep in turn (TASK_{10,100,1000}demos, TASK_defgoalnet_1000demos:
# `diffdef_jax.experiment.sweep_experiments`). Training stops at the limit with a checkpoint and
# the chunk exits 3 ("time limit reached; run again to resume"); the next call with the same
# arguments resumes from --workdir (runs/ by default: keep it on the machine between calls, e.g.
# outside any folder that the call re-sends). No stage starts after the limit, but a stage other
# than training (demos, controller data, closed-loop evaluation) runs to its end once started,
# so leave M well under the call's limit (default 6 of 10 minutes). Each stage's wall time per
# chunk goes to WORKDIR/RUN/stage_walls.jsonl. When every experiment asked for is finished, the
# sweep tables are written (`diffdef sweep --no-run`, TASK only) and each finished experiment is
# packed by `diffdef pack` into OUT/RUN.tar.gz (report, per-trial arrays, final parameters, no
# optimiser state; split into 16 MiB parts if larger) and the sweep folder into
# OUT/sweep_TASK-paper.tar.gz. Exit: 0 all done and packed, 3 a chunk ended at the time limit,
# other: an error.
#
# Python packages. The GPU image has python 3.12, JAX 0.11.x with CUDA (supported through
# diffdef_jax.compat), numpy, scipy, matplotlib, imageio, tqdm, absl-py, etils, msgpack,
# tensorstore, treescope, rich, pyyaml, humanize, aiofiles, simplejson, protobuf and psutil.
# It lacks these, or has other versions of them; bring them as wheels (Python 3.12, x86_64),
# downloaded on a machine with internet into one folder (WHEELS):
#
#   python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 \
#     --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
#     --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d WHEELS \
#     mujoco==3.17.0 mujoco-mjx==3.17.0 flax==0.12.8 optax==0.2.9 orbax-checkpoint==0.12.13 \
#     gin-config==0.5.0 trimesh==5.2.5 glfw==2.11.1 PyOpenGL==4.0.0 nest_asyncio==1.6.0
#
# (about 39 MiB; add tensorstore, etils, msgpack, treescope, humanize, simplejson, aiofiles,
# imageio-ffmpeg the same way where the image lacks them). With --wheels WHEELS the script
# installs them, once per machine, without an index:
#
#   python3 -m pip install -q --no-index --no-deps --no-compile --target SITE WHEELS/*.whl
#
# and puts SITE (default /tmp/site) and this checkout's src/ first on PYTHONPATH.
set -u
exp= task= minutes=6 workdir=runs out=paper_out preset=paper wheels= site=/tmp/site
while [ $# -gt 0 ]; do
  case "$1" in
    --exp) exp=$2; shift 2 ;;
    --task) task=$2; shift 2 ;;
    --minutes) minutes=$2; shift 2 ;;
    --workdir) workdir=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --preset) preset=$2; shift 2 ;;
    --wheels) wheels=$2; shift 2 ;;
    --site) site=$2; shift 2 ;;
    -h|--help) sed -n '2,/^set -u/p' "$0" | sed 's/^# \{0,1\}//;/^set -u/d'; exit 0 ;;
    *) echo "gpu_paper.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
if [ -z "$exp$task" ] || { [ -n "$exp" ] && [ -n "$task" ]; }; then
  echo "gpu_paper.sh: give exactly one of --exp NAME or --task TASK" >&2; exit 2
fi
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/.." && pwd)
export PYTHONUNBUFFERED=1 MUJOCO_GL=${MUJOCO_GL:-egl}
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
if [ -n "$wheels" ]; then
  if [ ! -f "$site/.diffdef_wheels_done" ]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
      --target "$site" "$wheels"/*.whl || exit 2
    touch "$site/.diffdef_wheels_done"
  fi
  export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONPATH="$root/src${PYTHONPATH:+:$PYTHONPATH}"
dd() { python3 -m diffdef_jax.cli "$@"; }

if [ -n "$task" ]; then
  exps=$(python3 -c "from diffdef_jax.experiment import sweep_experiments as s; print(' '.join(s('$task')))") || exit 2
else
  exps=$exp
fi
start=$(date +%s)
for e in $exps; do
  left=$(python3 -c "print(max(0.0, $minutes - ($(date +%s) - $start) / 60))")
  if python3 -c "import sys; sys.exit(0 if $left > 0.05 else 1)"; then :; else
    echo "time limit reached; run again to resume (next: $e)"; exit 3
  fi
  echo "=== $e ($preset, $left min left in this chunk)"
  dd experiment --exp "$e" --preset "$preset" --workdir "$workdir" --time_limit "$left"
  rc=$?
  [ $rc -eq 0 ] || exit $rc   # 3: the chunk ended at the time limit
done
mkdir -p "$out"
if [ -n "$task" ]; then
  dd sweep --task "$task" --preset "$preset" --workdir "$workdir" --no-run || exit $?
fi
for e in $exps; do
  dd pack --exp "$e" --preset "$preset" --workdir "$workdir" --out "$out" || exit $?
done
if [ -n "$task" ]; then
  sw="sweep_$task-$preset"
  [ "$preset" = cpu ] && sw="sweep_$task"   # the default preset has no suffix
  tar -czf "$out/$sw.tar.gz" -C "$workdir" "$sw" || exit $?
fi
ls -l "$out"
echo "all done: results packed in $out"
