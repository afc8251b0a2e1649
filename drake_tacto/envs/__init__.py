"""Gymnasium environments of drake-tacto (registered on import).

The step limits repeat ``grasp.MAX_EPISODE_STEPS`` and ``extract_train.MAX_EPISODE_STEPS``
as literals so that registering imports no Drake (a test checks that they agree).
"""

import gymnasium

gymnasium.register(
    id="drake_tacto/GraspApproach-v0",
    entry_point="drake_tacto.envs.grasp:GraspApproachEnv",
    max_episode_steps=50,
)

gymnasium.register(
    id="drake_tacto/PegExtraction-v0",
    entry_point="drake_tacto.envs.extract:make_peg_extraction_env",
    max_episode_steps=40,
)
