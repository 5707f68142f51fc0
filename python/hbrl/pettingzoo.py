"""The SPEC's stable name of the PettingZoo API (SPEC section 8): ``hbrl.pettingzoo.parallel_env``.

The environment lives in `hbrl.envs.pettingzoo`; this module re-exports its public names so that
code written against the SPEC keeps working.
"""

from hbrl.envs.pettingzoo import MultiUAVParallelEnv, agent_names, env, parallel_env

__all__ = ["MultiUAVParallelEnv", "agent_names", "env", "parallel_env"]
