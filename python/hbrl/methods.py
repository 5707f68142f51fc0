"""The methods: one record each, read by config, training, sweep and report.

A method says which of Phase 1's outputs Phase 2 uses (the paper's two transfer channels), whether
SAC learns at all, and how the report names and colours it. Adding a method is one `Method` record
in `METHODS` and, if it trains differently, its branch in `hbrl.training.run` (``learns``, ``bc``,
``seeds_replay``, ``transfers_belief`` and ``plus`` are what the runner reads).

| name | Phase 1 | channel 1: belief B* | channel 2: replay seeding | other |
| --- | --- | --- | --- | --- |
| ``hbrl`` | yes | yes | yes | the paper's method (Algorithm 2) |
| ``hbrl_plus`` | yes | yes | own demo buffer | the improved warm start (docs/training.md) |
| ``buffer_only`` | yes | no | yes | ablation |
| ``belief_only`` | yes | yes | no | ablation |
| ``bc`` | yes | yes | no | behaviour cloning of the actor, then SAC |
| ``sac`` | no | no | no | pure SAC |
| ``sac_plus`` | no | no | no | hbrl_plus's learner trained cold: the like-for-like baseline |
| ``lgcp`` | planner only | - | - | pure LGCP: the Phase-1 planner for all K episodes |

``hbrl_plus`` and ``sac_plus`` share one learner (``plus_learner``): the same critics, ensemble,
temperature and update rule (`hbrl.training.sac`), so that the comparison of the two isolates what the
warm start adds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from hbrl.errors import ConfigError

__all__ = [
    "AUTO_FIELDS", "METHODS", "METHOD_ORDER", "PLANNER_LABEL", "PLUS_LEARNER", "Method", "get_method",
    "method_default", "method_names", "resolve_method",
]

#: The fields whose default, ``"auto"``, means "the method's value", and that value for every
#: method that does not set its own in `Method.defaults`: the paper's choices.
AUTO_FIELDS: Mapping[str, Any] = MappingProxyType({
    "explore.planner": "pathmi",
    "train.critic_layer_norm": False,
    "train.n_critics": 2,
    "train.target_entropy_scale": 1.0,
})

#: The plus learner's values of the `AUTO_FIELDS` it shares with SAC: the levels its ablation
#: chose (docs/results.md "Making the warm start pay"), for hbrl_plus and sac_plus alike.
PLUS_LEARNER: Mapping[str, Any] = MappingProxyType({
    "train.critic_layer_norm": True,
    "train.n_critics": 10,
})


@dataclass(frozen=True)
class Method:
    """One method of Phase 2 (or the planner alone)."""

    name: str
    label: str  #: the report's name for it
    colour: str  #: the report's colour for it (matplotlib colour string)
    needs_buffer: bool  #: uses Phase-1 data (a warm-start buffer, or Phase 1 run inline)
    seeds_replay: bool  #: channel 2: Phase-1 transitions seed SAC's replay buffer
    transfers_belief: bool  #: channel 1: the Phase-1 belief B* starts the first SAC episode
    learns: bool = True  #: SAC trains (False: the planner flies every episode)
    bc: bool = False  #: behaviour-cloning pre-training of the actor on the buffer
    #: the improved warm start: demonstrations in a never-evicted buffer of their own mixed into
    #: each minibatch, offline updates, the planner in the loop (the ``train.*`` options of
    #: docs/training.md "hbrl_plus"; its BC pre-training is ``train.bc_pretrain``)
    plus: bool = False
    #: the plus learner (`hbrl.training.sac`'s own update with the ``train.*`` options of docs/training.md
    #: "The plus learner"); False: SB3's SAC update as the paper describes it
    plus_learner: bool = False
    #: values of `AUTO_FIELDS` for this method (those left out keep the paper's); for hbrl_plus
    #: the levels its ablation chose (docs/results.md "Making the warm start pay")
    defaults: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    ablation: str = ""  #: label in the transfer-channel ablation figure ("" : not in it)


METHODS: dict[str, Method] = {m.name: m for m in (
    Method("hbrl", "HBRL", "#d62728", needs_buffer=True, seeds_replay=True,
           transfers_belief=True, ablation="HBRL\n(both)"),
    Method("hbrl_plus", "HBRL+", "#e377c2", needs_buffer=True, seeds_replay=True,
           transfers_belief=True, bc=True, plus=True, plus_learner=True,
           defaults=MappingProxyType({"explore.planner": "pathmi_service", **PLUS_LEARNER})),
    Method("buffer_only", "SAC + buffer seeding", "#2ca02c", needs_buffer=True, seeds_replay=True,
           transfers_belief=False, ablation="buffer\nonly"),
    Method("belief_only", "SAC + belief transfer", "#9467bd", needs_buffer=True,
           seeds_replay=False, transfers_belief=True, ablation="belief\nonly"),
    Method("bc", "BC + SAC", "#ff7f0e", needs_buffer=True, seeds_replay=False,
           transfers_belief=True, bc=True),
    Method("sac", "Pure SAC", "#1f77b4", needs_buffer=False, seeds_replay=False,
           transfers_belief=False, ablation="Pure SAC\n(no transfer)"),
    Method("sac_plus", "SAC+ (HBRL+'s learner, cold)", "#17becf", needs_buffer=False,
           seeds_replay=False, transfers_belief=False, plus_learner=True,
           defaults=PLUS_LEARNER),
    Method("lgcp", "Pure LGCP (PathMI)", "#7f7f7f", needs_buffer=False, seeds_replay=False,
           transfers_belief=False, learns=False),
)}

#: The order in which reports list methods.
METHOD_ORDER: tuple[str, ...] = ("hbrl_plus", "sac_plus", "hbrl", "buffer_only", "belief_only",
                                 "bc", "sac", "lgcp")

#: The report's name and colour for the Phase-1 planner's own episodes.
PLANNER_LABEL = ("PathMI planner", "#222222")


def method_default(method: str, key: str, value: Any = "auto") -> Any:
    """``value``, or when it is ``"auto"`` the value of the `AUTO_FIELDS` field ``key``
    (``"section.field"``) for ``method``: its own `Method.defaults` entry, else the paper's."""
    if not (isinstance(value, str) and value == "auto"):
        return value
    m = METHODS.get(method)
    return m.defaults.get(key, AUTO_FIELDS[key]) if m is not None else AUTO_FIELDS[key]


def method_names() -> tuple[str, ...]:
    """Every method's name, in `METHODS` order."""
    return tuple(METHODS)


def get_method(name: str, field: str = "train.method") -> Method:
    """The record of ``name``; `hbrl.config.ConfigError` naming ``field`` if there is none."""
    try:
        return METHODS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"{field}: must be one of {', '.join(METHODS)}, got {name!r}") from None


def resolve_method(
    *, warm_start: bool, belief_transfer: bool = True, buffer_seeding: bool = True,
    bc: bool = False, method: str | None = None,
) -> str:
    """The method for the CLI flags: ``--method`` wins, then ``--bc``; with a warm-start buffer
    both channels give "hbrl", ``--no-belief-transfer`` "buffer_only", ``--no-buffer-seeding``
    "belief_only" (both off is an error); without a buffer "sac" (``--method hbrl`` runs
    Phase 1 inline)."""
    if method is not None:
        return get_method(method).name
    if bc:
        return "bc"
    if not warm_start:
        return "sac"
    if not belief_transfer and not buffer_seeding:
        raise ConfigError("train.method: --no-belief-transfer and --no-buffer-seeding "
                            "together switch both channels off; use --method sac for a cold start")
    if not belief_transfer:
        return "buffer_only"
    if not buffer_seeding:
        return "belief_only"
    return "hbrl"
