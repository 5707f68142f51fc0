"""hbrl: Hybrid Belief-Reinforcement Learning for multi-agent spatial exploration.

Modules, in the order data flows (docs/architecture.md has them all): `errors` (every
exception), `config` (the paper's parameters; imports nothing above `errors` and `grid`), `grid`
(cells, subregions, footprints), `demand` (ground truth), `belief` (LGCP belief; Rust core in
`_core`), `reference` (the NumPy references of the belief, the env's step and PathMI), `env`
(Gymnasium environment; `observation` its observation modes, `vector` its native vector env,
`pettingzoo` its multi-agent API), `pathmi` and `planners` (PathMI and Appendix A baselines),
`methods` and `resolve` (the method records; a config resolved against them), `buffer` (the
warm-start file), `explore` (Phase 1), `training` (Phase 2, SAC: `sac`, `policies`, `wrappers`,
`replay`, `runners`, ...), `runs`, `metrics`, `stats`, `comparison` and `report` (results),
`sweep` (experiments), `cli` (the ``hbrl`` command).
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
    # make_vec(ENV_ID, num_envs=E, vectorization_mode="vector_entry_point") -> hbrl.vector
    gymnasium.register(id=ENV_ID, entry_point="hbrl.env:MultiUAVEnv",
                       vector_entry_point="hbrl.vector:MultiUAVVectorEnv")

__all__ = ["ENV_ID", "__version__"]
