"""Gymnasium environments of drake-tacto (registered on import)."""

import gymnasium

gymnasium.register(
    id="drake_tacto/GraspApproach-v0",
    entry_point="drake_tacto.envs.grasp:GraspApproachEnv",
    max_episode_steps=50,
)
