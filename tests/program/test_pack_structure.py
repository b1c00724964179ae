"""The structure of a packed program: its runs are one vmapped learner, so one vector step holds
ONE update scan whatever the number of methods (traced on abstract states, nothing compiled)."""

from __future__ import annotations

import re

from mjx_vcf.config.train import TrainConfig

NON_CF = ("uniform", "per", "her", "her+per", "semantic-per", "vlm-rb")


def tiny(method: str) -> TrainConfig:
    return TrainConfig.for_method(
        method,
        env="FetchReach",
        backend="mujoco",
        num_envs=2,
        replay_capacity=2000,
        seeds=(1, 2),
        tensorboard=False,
        progress=False,
        **{"sac.hidden": (32, 32), "sac.batch_size": 32},
    ).validate()


def while_loops(text: str) -> int:
    return len(re.findall(r"stablehlo\.while", text))


def test_a_pack_of_methods_has_one_update_scan_per_vector_step():
    """The while loops of one vector step (the update scan, and the sum tree's level loops inside
    it where they are loops) do not grow with the methods: a prioritised run alone, with a
    priority-free one and the six non-counterfactual methods together lower to as many."""
    from mjx_vcf.program.program import Program

    counts = {
        len(methods): while_loops(Program([tiny(m) for m in methods]).vector_step_text())
        for methods in (("her+per",), ("her+per", "her"), NON_CF)
    }
    print(f"while loops per vector step by methods in the pack: {counts}")
    assert counts[1] >= 1
    assert counts[2] == counts[1] and counts[len(NON_CF)] == counts[1]
