"""hbrl: Hybrid Belief-Reinforcement Learning for multi-agent spatial exploration.

Layers, bottom up, one folder each (docs/architecture.md has every module): `errors` (every
exception) and `config` (the paper's parameters; imports nothing above `errors` and
`model.grid`); `model` (grid, ground-truth demand, the LGCP belief over the Rust core `_core`);
`reference` (the NumPy references of the belief, the env's step and PathMI); `envs` (the
Gymnasium env, its observations, native vector env, PettingZoo API, frames); `planners` (PathMI
scoring and the planner classes); `storage` (every file written and read back); `methods` and
`resolve` (the method records; a config resolved against them); `training` (Phase 1 and Phase 2,
SAC along SB3's seams); `results` (run records, metrics, comparisons, the report); `sweeps`
(experiments); `runtime` (processes, signals, threads, the machine); `cli` (the ``hbrl``
command), `deploy` and `rollout`. `belief` and `pettingzoo` are the SPEC's stable names of
`model.belief` and `envs.pettingzoo`.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

import gymnasium

try:
    __version__ = version("hbrl")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

ENV_ID = "hbrl/MultiUAV-v0"

if ENV_ID not in gymnasium.registry:
    # make_vec(ENV_ID, num_envs=E, vectorization_mode="vector_entry_point") -> hbrl.envs.vector
    gymnasium.register(id=ENV_ID, entry_point="hbrl.envs.env:MultiUAVEnv",
                       vector_entry_point="hbrl.envs.vector:MultiUAVVectorEnv")

__all__ = ["ENV_ID", "__version__"]
