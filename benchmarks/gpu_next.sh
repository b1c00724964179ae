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
  d)  # issue 3: FetchPush to 500k steps, 3 seeds (pick --num-envs from part a's numbers)
      timeout 560 python3 -m mjx_vcf.train --env FetchPush --method her --steps 500000 --num-envs "${PUSH_N:-256}" \
        --seeds 42,123,999 --checkpoint-every 1000000000 --out /tmp/runs/push_her --set tensorboard=false 2>&1 | grep -v -i "warp\|adroit"
      ;;
  e)  # issues 6 and 7: oracle-CF vs HER and the grid (one cell family per call)
      timeout 560 python3 -m mjx_vcf.cli grid experiments/fig1.yaml --out /tmp/runs/fig1 ${GRID_ONLY:+--only $GRID_ONLY} 2>&1 | tail -40
      ;;
  *) echo "unknown part $part"; exit 2 ;;
esac
(cd /tmp/runs && tar -cf "$OUT/runs_$part.tar" --exclude=checkpoints --exclude=tb . 2>/dev/null)
mkdir -p /tmp/jax_cache && tar -cf "$OUT/jax_cache.tar" -C /tmp/jax_cache .
ls -la "$OUT"
