"""The environments: the paper's system model as Gymnasium and PettingZoo environments.

`env` (`MultiUAVEnv`, registered as ``hbrl/MultiUAV-v0``: one step of the belief, the reward and
the dynamics), `observation` (what a policy observes: the paper's state, belief patches or maps),
`vector` (the native vector env of ``gymnasium.make_vec``), `pettingzoo` (one agent per UAV) and
`render` (frames of one state). `hbrl.pettingzoo` is the SPEC's stable name of
`hbrl.envs.pettingzoo`.
"""
