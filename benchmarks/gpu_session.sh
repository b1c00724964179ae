#!/usr/bin/env bash
# One run on a GPU host = a queue of jobs under one time budget, so a run that finishes its main job
# early spends the rest on the next owed measurement instead of idling.
#   with PyPI: bash benchmarks/device_prep.sh
#   GPU host:  in a copy of the checkout with its .whl, .devpkgs, .devruns (and .devcache) folders,
#              and OUT set: `BUDGET=570 bash benchmarks/gpu_session.sh push,verifier,replay`
# (benchmarks/README.md, "Running the GPU measurements on a remote GPU host", has the steps.)
# (GRID_ONLY=env=FetchPush,env=FetchSlide limits the `grid` part to those cells; GRID_JOBS its workers;
# GRID_MIN / GRID_MAX its seconds. On the same host a repeated `grid` resumes from /tmp/runs' checkpoints.)
# A job starts only if at least its minimum time is left, and is cut at the time left. Results land
# in $OUT (benchmark JSONs) and $OUT/runs.tar (run directories without checkpoints).
set -u
source benchmarks/device_env.sh
mkdir -p "$OUT" /tmp/runs
# Finished grid cells carried from the repo (device_prep.sh copies the GPU grids' results dirs into
# .devruns): the grid skips them. Only on a fresh machine: a warm one's /tmp/runs has newer checkpoints.
for d in .devruns/*/; do
  [ -d "$d" ] && [ ! -d "/tmp/runs/$(basename "$d")" ] && cp -r "$d" /tmp/runs/
done
budget=${BUDGET:-570}
t0=$SECONDS
left() { echo $((budget - (SECONDS - t0))); }
job() { # name min_s max_s command...
  local name=$1 min=$2 max=$3 l
  shift 3
  l=$(left)
  if ((l < min)); then echo "[session] skip $name: ${l}s left, needs ${min}s"; return; fi
  ((max > l)) && max=$l
  echo "[session $(date +%T)] $name (up to ${max}s)"
  timeout "$max" "$@" 2>&1 | tee -a "$OUT/session.log" | grep -v -i -E "^(Warp|Module) |^   (CUDA|Devices|Kernel|\"c|/)|adroit" | tail -40
  echo "[session $(date +%T)] $name done after $((SECONDS - t0))s of the call"
}
n=${PUSH_N:-512}
for part in ${1//,/ }; do
  case "$part" in
    push)  # FetchPush SAC+HER to 500k steps/seed, 3 seeds vmapped; one round per
      # evaluation, so the log separates compile, the warm-up round (physics + acting) and learning
      job push 300 555 python3 -m mjx_vcf train --env FetchPush --method her --steps 500000 --num-envs "$n" \
        --seeds 42,123,999 --out "/tmp/runs/push_her_n$n" --set tensorboard=false --set progress=false \
        --set eval_every=$((n * 50)) --set checkpoint_every=1000000000 ;;
    verifier)  # batched verifier vs the serial C-MuJoCo baseline (Fetch's Newton 100/50)
      job verifier 150 240 python3 benchmarks/verifier_bench.py --backend mjx --totals 16,1024,16384 --out "$OUT" ;;
    verifier16k)  # the 16,384-candidate point at Fetch's 100/50, one timed call (the 3-call
      # default did not fit the 240 s job beside the smaller points on the H200)
      job verifier16k 150 240 python3 benchmarks/verifier_bench.py --backend mjx --totals 16384 --repeats 1 \
        --out "$OUT/v16k" ;;
    verifier10)  # the same under the solver cap 10/10 (docs/PARITY.md, "Solver settings")
      job verifier10 150 240 python3 benchmarks/verifier_bench.py --backend mjx --totals 1024,16384 --repeats 1 \
        --solver-iterations 10 --ls-iterations 10 --out "$OUT/solver10" ;;
    push10)  # the Push run under the solver cap 10/10 (only once `sweep` showed MJX parity)
      job push10 300 555 python3 -m mjx_vcf train --env FetchPush --method her --steps 500000 --num-envs "$n" \
        --seeds 42,123,999 --out "/tmp/runs/push_her_n${n}_solver10" --set tensorboard=false --set progress=false \
        --set eval_every=$((n * 50)) --set checkpoint_every=1000000000 --set solver_iterations=10 \
        --set ls_iterations=10 ;;
    replay)  # sum-tree PER vs flashbax, and its share of a training step (3 seeds vmapped)
      job replay 100 250 python3 benchmarks/replay_bench.py --out "$OUT" --seeds 3 ;;
    grid)  # every non-VLM cell as three packs (one Program per env), one worker each;
      # 24 single-cell workers spent the whole call compiling (results/h100_2026-12-14/grid_jobs24_attempt.md)
      # --time-limit: the packs checkpoint at their last round boundary that fits and exit before
      # the job's timeout would kill them mid-chunk (a repeated call resumes from there).
      gmax=${GRID_MAX:-540}; (($(left) < gmax)) && gmax=$(left)
      job grid "${GRID_MIN:-400}" "$gmax" python3 -m mjx_vcf.cli grid experiments/gpu_session.yaml --out /tmp/runs/gpu_session \
        --pack --jobs "${GRID_JOBS:-3}" --compile-cache /tmp/jax_cache --time-limit $((gmax - 30)) \
        ${GRID_ONLY:+--only "$GRID_ONLY"} ;;
    fig1)  # the paper's Figure 1 at 500k (experiments/fig1_500k.yaml): the unit FIG1_ONLY names, e.g.
      # env=FetchSlide, its cells one packed program (one learner of 8 methods x 3 seeds); the pack
      # checkpoints at its last round boundary that fits and stops; a repeated call on the same host resumes.
      fmax=$(left)
      job fig1 240 "$fmax" python3 -m mjx_vcf.cli grid experiments/fig1_500k.yaml --out /tmp/runs/fig1_500k \
        --pack --jobs "${FIG1_JOBS:-1}" --compile-cache /tmp/jax_cache --time-limit $((fmax - 40)) --no-report \
        --only "${FIG1_ONLY:?name the unit: FIG1_ONLY=env=FetchSlide,method=uniform,...}" ;;
    packbench)  # what packing buys on the GPU: three methods alone vs packed (compile + round times)
      job packbench 200 400 python3 benchmarks/pack_bench.py --env FetchPush --methods her,per,oracle-cf \
        --num-envs 64 --backend mjx --rounds 2 --out "$OUT" ;;
    packher)  # Figure 1's `her` cell alone at its 200 envs per seed (the baseline of pack8, same host)
      job packher 120 300 python3 benchmarks/pack_bench.py --env FetchPush --methods her --num-envs 200 \
        --backend "${PACK_BACKEND:-mjx}" --rounds 2 --skip-single --out "$OUT/packher_${PACK_BACKEND:-mjx}" ;;
    pack8)  # Figure 1's 8 non-VLM methods as one packed program (one learner of 8 x 3 seeds), 200 envs
      # per seed: its learning round against packher's is what one pack per env costs over one cell
      job pack8 200 450 python3 benchmarks/pack_bench.py --env FetchPush --num-envs 200 \
        --backend "${PACK_BACKEND:-mjx}" --rounds 2 --skip-single --out "$OUT/pack8_${PACK_BACKEND:-mjx}" ;;
    reduction)  # are a vmapped learner's members bit-equal at every member count on this device
      job reduction 30 150 python3 benchmarks/reduction_width_bench.py --settings current --out "$OUT" ;;
    sweep)  # solver settings' throughput and contact parity at the training batch
      # (closed loop too: open-loop replays through contact diverge at 10/10 in MJX on CPU, docs/PARITY.md)
      job sweep 150 300 python3 benchmarks/env_bench.py --tasks FetchPush --backend mjx --batches 1536 --steps 10 \
        --solver-sweep 100/50,10/10,4/8 --sweep-batch 1536 --sweep-tasks FetchPush --sweep-closed-loop --out "$OUT" ;;
    trainbench)  # physics vs learner per vector step at two env counts
      job trainbench 150 240 python3 benchmarks/train_bench.py --env FetchPush --num-envs 128,512 --rounds 2 \
        --backend mjx --out "$OUT" ;;
    mjxenv)  # MJX-JAX env throughput, the baseline beside warpenv on the same machine
      job mjxenv 120 300 python3 benchmarks/env_bench.py --tasks "${ENV_TASKS:-FetchPush,FetchSlide}" --backend mjx \
        --batches "${ENV_BATCHES:-1,256,1536,4096,16384}" --steps 10 --out "$OUT/mjx" ;;
    warpenv)  # MuJoCo Warp env throughput (needs warp-lang on PYTHONPATH: benchmarks/README.md, "warp")
      job warpenv 60 300 python3 benchmarks/env_bench.py --tasks "${ENV_TASKS:-FetchPush,FetchSlide}" --backend warp \
        --batches "${ENV_BATCHES:-1,256,1536,4096,16384}" --steps 10 --warp-graph-mode "${WARP_GRAPH_MODE:-warp}" \
        --out "$OUT/warp" ;;
    warpparity)  # warp (and MJX-JAX where WARP_PARITY_BACKENDS names it) against C MuJoCo, all tasks
      job warpparity 100 330 python3 benchmarks/warp_parity.py --tasks all --episodes 200 \
        --backends "${WARP_PARITY_BACKENDS:-warp}" --solvers 100/50,10/10 --out "$OUT" ;;
    pushwarp)  # the 500k x 3-seed FetchPush SAC+HER run on the warp backend
      job pushwarp 200 580 python3 -m mjx_vcf train --env FetchPush --method her --steps 500000 --num-envs "$n" \
        --seeds 42,123,999 --backend warp --out "/tmp/runs/push_her_warp_n$n" --set tensorboard=false \
        --set progress=false --set eval_every=$((n * 50)) --set checkpoint_every=1000000000 ;;
    verifierwarp)  # the batched verifier on warp
      job verifierwarp 100 240 python3 benchmarks/verifier_bench.py --backend warp --totals 16,1024,16384 \
        --repeats 2 --out "$OUT/vwarp" ;;
    threads)  # the threaded C-MuJoCo backend on the host's cores (compare with mjxenv / warpenv)
      job threads 60 240 python3 benchmarks/thread_bench.py --tasks "${THREAD_TASKS:-FetchPush}" \
        --collisions "${THREAD_COLLISIONS:-trimmed}" --batches "${THREAD_BATCHES:-64,1536}" \
        --threads "${THREAD_COUNTS:-1,4,16}" --steps 3 --out "$OUT/threads" ;;
    learner)  # the learner step's breakdown: Group.updates against the bare SAC update (3 seeds vmapped)
      job learner 120 240 python3 benchmarks/learner_bench.py --env FetchPush --num-envs "$n" \
        --methods "${LEARNER_METHODS:-her,her+per}" --backend mjx --out "$OUT" ;;
    startup)  # start-up to the first training chunk: empty compilation cache, then warm (and a resume)
      job startup 150 420 python3 benchmarks/startup_bench.py --env FetchPush --backend mjx --num-envs "$n" \
        --out "$OUT" ;;
    *) echo "[session] unknown part $part" ;;
  esac
done
nvidia-smi --query-gpu=name --format=csv,noheader > "$OUT/gpu.txt" 2>/dev/null
(cd /tmp/runs && tar -cf "$OUT/runs.tar" --exclude=checkpoints --exclude=tb . 2>/dev/null)
# The compiled programs, for the next run on a fresh host of the same GPU kind: move the tar to
# .devcache/jax_cache.tar and copy .devcache to the host (device_env.sh unpacks it). Cache keys
# include the program, jax version and GPU kind, so it only helps unchanged code on that kind.
# Kept under 36 MB so it fits beside the wheels where a copy to the host is capped at 64 MiB.
if [ -d /tmp/jax_cache ] && [ "$(du -sm /tmp/jax_cache | cut -f1)" -le 36 ]; then
  tar -cf "$OUT/jax_cache_$(tr ' ' '_' < "$OUT/gpu.txt" | tr -cd '[:alnum:]_').tar" -C /tmp/jax_cache .
fi
ls -la "$OUT"
