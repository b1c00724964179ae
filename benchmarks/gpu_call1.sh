#!/usr/bin/env bash
# GPU call 1: FetchReach (target >= 0.95 by 20k steps) and FetchPush SAC+HER, 3 seeds vmapped.
source benchmarks/device_env.sh
python3 -c "import jax, mujoco; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__)"
R=/tmp/runs; mkdir -p $R
common="--seeds 42,123,999 --checkpoint-every 1000000000 --set tensorboard=false"
timeout 150 python3 -m mjx_vcf train --env FetchReach --method her --steps 20000 --num-envs 16 --eval-every 2000 --out $R/reach_her_n16 $common 2>&1 | grep -v -i "warp\|adroit"
timeout ${PUSH_S:-400} python3 -m mjx_vcf train --env FetchPush --method her --steps 500000 --num-envs ${PUSH_N:-128} --out $R/push_her_n${PUSH_N:-128} $common 2>&1 | grep -v -i "warp\|adroit"
cd $R && tar -cf $OUT/runs.tar --exclude=checkpoints --exclude=tb . && ls -la $OUT
