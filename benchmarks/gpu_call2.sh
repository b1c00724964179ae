#!/usr/bin/env bash
# GPU call 2: env throughput over batch sizes (MJX FetchPush) and FetchReach SAC+HER to 20k steps.
source benchmarks/device_env.sh
R=/tmp/runs; mkdir -p $R $OUT
timeout 200 python3 benchmarks/env_bench.py --tasks FetchPush --backend mjx --batches 1,1024,8192 --steps 10 --out $OUT 2>&1 | grep -v -i "warp\|adroit"
timeout 300 python3 -m mjx_vcf train --env FetchReach --method her --steps 20000 --num-envs 16 --eval-every 2000 --out $R/reach_her_n16 --seeds 42,123,999 --checkpoint-every 1000000000 --set tensorboard=false 2>&1 | grep -v -i "warp\|adroit"
cd $R && tar -cf $OUT/runs2.tar --exclude=checkpoints --exclude=tb . ; ls $OUT
