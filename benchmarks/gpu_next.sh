#!/usr/bin/env bash
# The GPU work still owed, in priority order, sized for ~9.5-minute `device` calls.
#   here:   bash benchmarks/device_prep.sh
#   device: carry [".whl", ".devpkgs", ".devcache"], command `bash benchmarks/gpu_next.sh PART`
# Each part ends by packing the compilation cache into $OUT/jax_cache.tar; copy it to
# .devcache/jax_cache.tar here before the next call so the next part skips recompiling.
set -u
source benchmarks/device_env.sh
mkdir -p "$OUT" /tmp/runs
part=${1:-a}
log() { echo "[gpu_next $(date +%H:%M:%S)] $*"; }
case "$part" in
  p)  # issues 2/3: the probes that pick the Push-500k settings: the learner/physics split at 512 envs
      # per seed, solver settings' cost and contact parity, XLA command buffers for while loops
      timeout 220 python3 benchmarks/train_bench.py --env FetchPush --num-envs 512 --rounds 2 --backend mjx \
        --out "$OUT" 2>&1 | grep -v -i "warp\|adroit"
      timeout 200 python3 benchmarks/env_bench.py --tasks FetchPush --backend mjx --batches 1536 --steps 10 \
        --solver-sweep 100/50,4/8,2/4 --sweep-batch 1536 --sweep-tasks FetchPush --out "$OUT" 2>&1 | grep -v -i "warp\|adroit"
      XLA_FLAGS="$XLA_FLAGS --xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE" \
        timeout 110 python3 benchmarks/env_bench.py --tasks FetchPush --backend mjx --batches 1536 --steps 10 \
        --out "$OUT/cmdbuf" 2>&1 | grep -v -i "warp\|adroit"
      ;;
  a)  # issue 2: where the per-step time goes, and the XLA flags that could cut launch overhead
      for flags in "" "--xla_gpu_enable_command_buffer=" "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUSTOM_CALL,CONDITIONAL,WHILE"; do
        log "env bench with XLA_FLAGS+='$flags'"
        XLA_FLAGS="$XLA_FLAGS $flags" timeout 150 python3 benchmarks/env_bench.py --tasks FetchPush --backend mjx \
          --batches 1,4096 --steps 10 --out "$OUT/flags_${#flags}" 2>&1 | grep -v -i "warp\|adroit"
      done
      timeout 200 python3 benchmarks/train_bench.py --env FetchPush --num-envs 64 --rounds 2 --out "$OUT" 2>&1 | grep -v -i "warp\|adroit"
      ;;
  b)  # issue 2: the full sweep and the solver settings with contact parity
      timeout 560 python3 benchmarks/env_bench.py --tasks FetchPush,FetchSlide --backend mjx --batches 1,256,4096,16384 --steps 10 \
        --solver-sweep 100/50,10/10,4/8,2/4 --sweep-batch 4096 --sweep-tasks FetchPush --out "$OUT" 2>&1 | grep -v -i "warp\|adroit"
      ;;
  c)  # issues 4 and 6: replay and verifier throughput
      timeout 250 python3 benchmarks/replay_bench.py --out "$OUT" --seeds 3 2>&1 | tail -20
      timeout 300 python3 benchmarks/verifier_bench.py --backend mjx --totals 1,16,256,1024,4096,16384 --out "$OUT" 2>&1 | grep -v -i "warp\|adroit"
      ;;
  d)  # issue 3: FetchPush to 500k steps, 3 seeds vmapped, one round (PUSH_N envs x 50 steps) per
      # evaluation so the log separates compile, the warm-up round (physics + acting only) and the
      # learning rounds; the run directory (without checkpoints) comes back even on a timeout
      n=${PUSH_N:-512}
      timeout ${PUSH_TIMEOUT:-555} python3 -m mjx_vcf.train --env FetchPush --method her --steps 500000 --num-envs "$n" \
        --seeds 42,123,999 --out /tmp/runs/push_her_n$n --set tensorboard=false --set eval_every=$((n * 50)) \
        --set checkpoint_every=1000000000 2>&1 | grep -v -i "warp\|adroit" | tail -30
      ;;
  e)  # issues 6 and 7: oracle-CF vs HER and the grid (one cell family per call)
      timeout 560 python3 -m mjx_vcf.cli grid experiments/fig1.yaml --out /tmp/runs/fig1 ${GRID_ONLY:+--only $GRID_ONLY} 2>&1 | tail -40
      ;;
  f)  # issue 7: every non-VLM cell (8 methods x 3 envs x 3 seeds) in one call, 24 worker processes
      timeout ${GRID_TIMEOUT:-540} python3 -m mjx_vcf.cli grid experiments/gpu_session.yaml --out /tmp/runs/gpu_session \
        --jobs ${GRID_JOBS:-24} --compile-cache /tmp/jax_cache 2>&1 | grep -v -i "warp\|adroit" | tail -40
      nvidia-smi --query-gpu=name --format=csv,noheader > /tmp/runs/gpu_session/gpu.txt 2>/dev/null
      ;;
  *) echo "unknown part $part"; exit 2 ;;
esac
(cd /tmp/runs && tar -cf "$OUT/runs_$part.tar" --exclude=checkpoints --exclude=tb . 2>/dev/null)
mkdir -p /tmp/jax_cache && tar -cf "$OUT/jax_cache.tar" -C /tmp/jax_cache .
ls -la "$OUT"
