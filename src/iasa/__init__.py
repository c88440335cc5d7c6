"""Intervention-Aware Shared Autonomy: copilots that assist a pilot on Lunar Lander."""

from gymnasium.envs.registration import register, registry

from iasa.mkl import request_reproducible

# before torch computes anything: MKL reads its reproducibility setting at its first call
request_reproducible()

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
