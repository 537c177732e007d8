#!/usr/bin/env bash
# On the GPU host (no network), in a copy of the tree that carries .device/ (staged by dev/device_prepare.sh):
# installs the staged stack if the host is fresh, then runs one plan. Times in $OUT/times.txt, results under $OUT.
#   bash dev/device_call.sh ft       # fine-tune the shipped policy + 256-episode evaluation (device_finetune.sh), ~9 min
#   bash dev/device_call.sh bench    # world bench, the default (sleep + awake list) / sleep off / sleep without the
#                                        # list: fixed command, the shipped policy acting, its train figure; GPU tests, ~8 min
#   bash dev/device_call.sh tests    # the GPU tests of the soil engine and of sleeping only, ~3 min
#   bash dev/device_call.sh sweep    # the bench over num_envs with the naive reference (SWEEP: overrides), ~3 min
#   bash dev/device_call.sh quick    # the GPU tests of the soil engine and of sleeping (200 s at most), then the
#                                        # default row (sleep + awake list) and the sleep-off row (same call: comparable;
#                                        # no train figure; with the policy's profile): 4.4 min on an H200
#   bash dev/device_call.sh min      # the default row (150 policy steps; TRAIN=1: its train figure), then the soil GPU tests in
#                                        # what is left of LIMIT_S
#   bash dev/device_call.sh compare  # the GPU tests (TESTS_S, 120 s at most), this tree's rows (BENCH_ROWS; TRAIN=1
#                                        # adds their train figure), then the default row of each base commit
#                                        # (.device/c/bases/, staged by BASE="<commit> ..." device_prepare.sh), same
#                                        # call, with the policy's profile
# Env: FT_S (fine-tune seconds, 330), LIMIT_S (this call's limit, 570: the GPU tests get what is left), BENCH_ROWS
# (device_bench.sh's ROWS), TRAIN_ITERS (4), TRAIN (1; 0 skips the train figure) and POLICY_STEPS (300: the shipped
# policy acting) for a shorter bench, GPU_TESTS (the test files of the GPU tests).
set -u
export T0=$(date +%s)
el() { echo $(( $(date +%s) - T0 )); }
PLANS="ft bench tests sweep quick min compare"
plan=${1:?"plan: $PLANS"}
# an unknown plan fails here, before anything is installed
case " $PLANS " in *" $plan "*) ;; *) echo "unknown plan '$plan' ($PLANS)"; exit 2 ;; esac
bash .device/b/install.sh > $OUT/install.log 2>&1 || { tail -3 $OUT/install.log; echo "install failed (stage .device/ with dev/device_prepare.sh first)"; exit 3; }
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .device/c/wheels/*.whl
export PYTHONPATH=$PWD:/tmp/site ROCKRL_COMMIT=$(cat .device/c/commit.txt)
if [ -f .device/c/kcache.tar.xz ]; then  # the kernels compiled here for sm_90 (dev/warp_cache.py): no NVRTC run
  mkdir -p /tmp/kcache && tar xJf .device/c/kcache.tar.xz -C /tmp/kcache && export WARP_CACHE_PATH=/tmp/kcache
  for k in .device/c/bases/*/kcache.tar.xz; do [ -f "$k" ] && tar xJf "$k" -C /tmp/kcache; done
fi
echo "installed at $(el) s ($(nvidia-smi --query-gpu=name --format=csv,noheader))" >> $OUT/times.txt
gpu_tests() {
  timeout $(( ${LIMIT_S:-570} - $(el) )) python3 -m pytest -q -n 0 -m gpu -p no:cacheprovider -rA \
    ${GPU_TESTS:-tests/test_sleep.py tests/test_dem.py} > $OUT/pytest_gpu.log 2>&1
  echo "pytest rc $? at $(el) s" >> $OUT/times.txt
  grep -E "^(PASSED|FAILED|ERROR)|passed|failed" $OUT/pytest_gpu.log | tail -20
}
# what every bench row adds: the shipped policy acting, and its train figure unless TRAIN=0 (read at each call: a plan
# may set POLICY_STEPS or TRAIN_ITERS for its rows only)
policy_extra() { echo "policy=assets/policies/rockrl_ppo.pt train_iters=${TRAIN_ITERS:-4} policy_steps=${POLICY_STEPS:-300}"; }
row_summary() {  # a summary line per bench JSON $@
  for f in "$@"; do python3 -c "
import json; r = json.load(open('$f'))['runs'][0]
print('$f', {k: r.get(k) for k in ('num_envs', 'env_steps_per_s', 'policy_env_steps_per_s', 'train_steps_per_s',
                                   'asleep_share', 'policy_asleep_share', 'policy_list_builds_per_grain_step', 'policy_due_share',
                                   'policy_lists_renewed_per_due_rebuild',
                                   'asleep_warp_share', 'gpu_mem_gb', 'policy_world_env_steps_per_s',
                                   'policy_host_ms_per_step', 'list_overflows', 'skin_violations')})" || true; done
}
bench_rows() {  # device_bench.sh's rows $1; a summary line per row, JSON + logs in one tar
  ROWS=$1 EXTRA=$(policy_extra) bash dev/device_bench.sh
  echo "bench at $(el) s" >> $OUT/times.txt
  row_summary $OUT/bench_*.json
  (cd $OUT && tar czf bench.tar.gz bench_*.json bench_*.log && rm -f bench_*.json bench_*.log)  # <= 8 files back
}
case $plan in
  ft)
    FT_S=${FT_S:-330} bash dev/device_finetune.sh
    cat $OUT/gpu.txt; tail -3 $OUT/train.log; tail -14 $OUT/eval.log ;;
  bench)
    bench_rows "${BENCH_ROWS:-"default|;sleep_off|sim.sleep.enabled=false"}"
    gpu_tests ;;
  quick)
    LIMIT_S=$(( $(el) + 200 )) GPU_TESTS="tests/test_dem.py tests/test_sleep.py" gpu_tests
    TRAIN=0 bench_rows "${BENCH_ROWS:-"default|;sleep_off|sim.sleep.enabled=false"}" ;;
  compare)  # the GPU tests (TESTS_S, 120 s at most), this tree's rows, then each base commit's default row (its tree
    # in /tmp/base_<commit>, the beds shared); all rows of one call, so comparable
    ls .device/c/bases/*/tree.tar.gz > /dev/null 2>&1 || { echo "no base: BASE=<commit> dev/device_prepare.sh"; exit 2; }
    LIMIT_S=$(( $(el) + ${TESTS_S:-120} )) GPU_TESTS=${GPU_TESTS:-"tests/test_sleep.py \
      tests/test_dem.py::test_grid_of_the_due_envs_only_gives_their_brute_force_lists"} gpu_tests
    export DEADLINE=$(( T0 + ${LIMIT_S:-570} ))  # device_bench.sh skips the rows that would not finish
    # this tree's rows first: where the time runs out, a base row is the one skipped
    TRAIN=${TRAIN:-0} bench_rows "${BENCH_ROWS:-"default|"}"
    for dir in .device/c/bases/*/; do
      c=$(basename "$dir") && b=/tmp/base_$c
      rm -rf "$b" && mkdir -p "$b" && tar xzf "$dir/tree.tar.gz" -C "$b" && ln -s $PWD/outputs "$b/"
      (cd "$b" && PYTHONPATH=$b:/tmp/site ROCKRL_COMMIT=$c ROWS="base_$c|" EXTRA=$(policy_extra) TRAIN=0 \
        bash "$OLDPWD/dev/device_bench.sh")  # this tree's script: a base tree holds no dev/
      echo "base $c row at $(el) s" >> $OUT/times.txt
      row_summary $OUT/bench_base_$c.json
    done
    (cd $OUT && tar czf bench_base.tar.gz bench_base_* && rm -f bench_base_*.json bench_base_*.log) ;;
  min)  # ~5 min: the default row first (the headline figure), then the soil engine's GPU tests
    TRAIN=${TRAIN:-0} POLICY_STEPS=${POLICY_STEPS:-150} bench_rows "${BENCH_ROWS:-"default|"}"
    GPU_TESTS=tests/test_dem.py gpu_tests ;;
  sweep)  # the num_envs sweep with the naive reference (SWEEP_ENVS: counts, comma-separated), of SWEEP (overrides; default: none)
    python3 -m rockrl.bench part=world device=cuda:0 "num_envs=[${SWEEP_ENVS:-1024,4096,8192}]" steps=10 naive=1 train=0 \
      profile=1 ${SWEEP-} out=$OUT/bench_sweep.json > $OUT/bench_sweep.log 2>&1
    echo "sweep rc $? at $(el) s" >> $OUT/times.txt; tail -8 $OUT/bench_sweep.log ;;
  tests) gpu_tests ;;
esac
[ -n "${WARP_CACHE_PATH:-}" ] && echo "kernel cache after the run (a new hash = a module the cache missed):" \
  $(ls $WARP_CACHE_PATH/*/) >> $OUT/times.txt
cat $OUT/times.txt
