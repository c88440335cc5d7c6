"""Intervention-Aware Shared Autonomy: copilots that assist a pilot on Lunar Lander."""

import os

# MKL rounds a float32 product by where its operands lie in memory (seen on an AMD
# EPYC) unless its conditional numerical reproducibility is on; it is read when MKL
# loads, so before torch is imported (a MKL_CBWR already set is kept). Without it a
# population's member could differ from its solo run in the last bits.
os.environ.setdefault("MKL_CBWR", "AVX2,STRICT")

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

if "iasa/LunarLander-v0" not in registry:
    register(id="iasa/LunarLander-v0", entry_point="iasa.lander:make_lander")
if "iasa/CopilotLunarLander-v0" not in registry:
    register(id="iasa/CopilotLunarLander-v0", entry_point="iasa.copilot_env:CopilotLunarLander")
if "iasa/CopilotLunarLanderContinuous-v0" not in registry:
    register(
        id="iasa/CopilotLunarLanderContinuous-v0",
        entry_point="iasa.continuous_env:CopilotLunarLanderContinuous",
    )
