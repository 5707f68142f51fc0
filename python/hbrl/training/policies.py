"""SAC's policy as hbrl builds it (SB3's seams: ``policy`` and ``policy_kwargs``).

* `policy_spec`: SB3's ``"MlpPolicy"`` for a Box observation, ``"MultiInputPolicy"`` for a Dict
  one; with ``train.critic_layer_norm`` critics whose hidden layers are Linear -> LayerNorm ->
  ReLU (RLPD, Ball et al. 2023), ``train.n_critics`` of them (SB3's ``n_critics``); ``"map"``
  observations read by NatureCNN or flattened (`map_extractor`).
* `ent_coef` and `target_entropy`: SAC's temperature from ``train.ent_coef_init`` and
  ``train.target_entropy_scale``, in SB3's forms.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import CombinedExtractor, create_mlp
from stable_baselines3.sac.policies import SACPolicy

from hbrl.config import TrainConfig
from hbrl.envs.observation import CNN_MIN
from hbrl.methods import method_default

__all__ = ["LayerNormCritic", "LayerNormMultiInputPolicy", "LayerNormSACPolicy", "ent_coef",
           "map_extractor", "policy_class", "policy_spec", "target_entropy"]


def _dropout(p: float) -> type[th.nn.Module]:
    """A Dropout of rate ``p`` that SB3's `create_mlp` can build (it passes the layer's width)."""

    class Dropout(th.nn.Dropout):
        def __init__(self, _features: int) -> None:
            super().__init__(p)

    return Dropout


class LayerNormCritic(ContinuousCritic):
    """SB3's `ContinuousCritic` with LayerNorm after every hidden Linear layer (RLPD), and with
    ``dropout > 0`` Dropout before each LayerNorm (DroQ, Hiraoka et al. 2022: Linear -> Dropout
    -> LayerNorm -> ReLU; active in the critics' own updates, off when they act or evaluate and
    in the target critics, which never train)."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Box,
                 net_arch: list[int], features_extractor: Any, features_dim: int,
                 activation_fn: type[th.nn.Module] = th.nn.ReLU, normalize_images: bool = True,
                 n_critics: int = 2, share_features_extractor: bool = True,
                 dropout: float = 0.0) -> None:
        super().__init__(observation_space, action_space, net_arch, features_extractor,
                         features_dim, activation_fn, normalize_images, 0,
                         share_features_extractor)
        self.n_critics = n_critics
        action_dim = int(np.prod(action_space.shape))
        post: list[type[th.nn.Module]] = [th.nn.LayerNorm]
        if dropout > 0:
            post = [_dropout(dropout), th.nn.LayerNorm]
        for idx in range(n_critics):
            q_net = th.nn.Sequential(*create_mlp(features_dim + action_dim, 1, net_arch,
                                                 activation_fn, post_linear_modules=post))
            self.add_module(f"qf{idx}", q_net)
            self.q_networks.append(q_net)


class LayerNormSACPolicy(SACPolicy):
    """SB3's SAC policy with `LayerNormCritic` critics (``critic_dropout``: their Dropout rate)."""

    def __init__(self, *args: Any, critic_dropout: float = 0.0, **kwargs: Any) -> None:
        self._critic_dropout = float(critic_dropout)  # read by make_critic during the build
        super().__init__(*args, **kwargs)

    def make_critic(self, features_extractor: Any = None) -> ContinuousCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return LayerNormCritic(**critic_kwargs, dropout=self._critic_dropout).to(self.device)


class LayerNormMultiInputPolicy(LayerNormSACPolicy):
    """The same for Dict observations (SB3's ``MultiInputPolicy`` features extractor)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("features_extractor_class", CombinedExtractor)
        super().__init__(*args, **kwargs)


def policy_spec(train: TrainConfig, observation_space: spaces.Space) -> tuple[Any, dict[str, Any]]:
    """``(policy, policy_kwargs)`` for SB3's SAC: ``"MlpPolicy"`` (Box: "state", "patch") or
    ``"MultiInputPolicy"`` (Dict: "map"), net_arch ``train.hidden``; the LayerNorm classes with
    ``train.critic_layer_norm`` (and their Dropout with ``train.critic_dropout``); ``n_critics``
    only when it differs from SB3's 2."""
    is_dict = isinstance(observation_space, spaces.Dict)
    kwargs: dict[str, Any] = {"net_arch": list(train.hidden)}
    if is_dict and map_extractor(train, observation_space) == "cnn":
        kwargs["normalize_images"] = False  # float channels on a unit scale: SB3 runs NatureCNN
    n_critics = int(method_default(train.method, "train.n_critics", train.n_critics))
    if n_critics != 2:
        kwargs["n_critics"] = n_critics
    if method_default(train.method, "train.critic_layer_norm", train.critic_layer_norm):
        if train.critic_dropout > 0:
            kwargs["critic_dropout"] = train.critic_dropout
        return (LayerNormMultiInputPolicy if is_dict else LayerNormSACPolicy), kwargs
    return ("MultiInputPolicy" if is_dict else "MlpPolicy"), kwargs


def map_extractor(train: TrainConfig, observation_space: spaces.Space) -> str:
    """``"cnn"`` or ``"flatten"``: how the policy reads the ``"maps"`` of a Dict observation,
    ``train.map_extractor`` with ``"auto"`` resolved by the maps' size (`hbrl.envs.observation.CNN_MIN`).

    With ``"cnn"`` one NatureCNN per network (actor, critic, target) feeds all ``n_critics`` Q heads;
    ``"flatten"`` gives each Q head a first layer as wide as the map (3 H W inputs)."""
    if train.map_extractor != "auto":
        return train.map_extractor
    maps = observation_space["maps"] if isinstance(observation_space, spaces.Dict) else None
    fits = maps is not None and maps.shape is not None and min(maps.shape[1:]) >= CNN_MIN
    return "cnn" if fits else "flatten"


def policy_class(policy: Any) -> type[SACPolicy]:
    """The class behind a `policy_spec` name."""
    return SAC.policy_aliases[policy] if isinstance(policy, str) else policy  # type: ignore[return-value]  # SB3 types policy_aliases values as BasePolicy classes


def ent_coef(train: TrainConfig) -> str | float:
    """SB3's ``ent_coef`` from ``train.ent_coef_init``: ``"auto"`` (learned, initial 1.0),
    ``"auto_<init>"`` (learned from ``init``) or a fixed number."""
    value = train.ent_coef_init
    return value if value.startswith("auto") else float(value)


def target_entropy(train: TrainConfig, action_dim: int) -> float:
    """SAC's target entropy, ``-target_entropy_scale * dim(A)`` (the paper's Table: -dim(A), SB3's
    "auto"; the method's scale when the field is "auto")."""
    scale = float(method_default(train.method, "train.target_entropy_scale",
                                 train.target_entropy_scale))
    return -scale * float(action_dim)
