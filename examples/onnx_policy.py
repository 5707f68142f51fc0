"""Fly an exported policy in the simulator: onnxruntime computes every action, hbrl only simulates.

The ONNX file of ``hbrl export`` carries the run's env config in its metadata, so the file alone
rebuilds the environment it was trained on::

    hbrl train --preset small --out runs/demo
    hbrl export runs/demo --format onnx --out policy.onnx
    python examples/onnx_policy.py policy.onnx --seeds 0 1

Needs ``pip install 'hbrl[deploy]'``. On a vehicle, the same ``session.run`` takes the observation
built from the vehicle's own state and belief (layout: the file's ``observation_layout``).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import onnxruntime as ort

from hbrl.config import EnvConfig
from hbrl.envs.env import MultiUAVEnv


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="ONNX file from `hbrl export` (observation state or patch)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="episode seeds")
    args = ap.parse_args()
    session = ort.InferenceSession(args.model, providers=["CPUExecutionProvider"])
    meta = session.get_modelmeta().custom_metadata_map
    env = MultiUAVEnv(EnvConfig.from_dict(json.loads(meta["env_config"])))
    d_max = float(meta["d_max"])
    print(f"{meta['method']} policy of hbrl {meta['hbrl_version']}: {meta['observation']} "
          f"observation, {meta['action_dim']} action values x {d_max:g} m per step")
    for seed in args.seeds:
        obs, _ = env.reset(seed=seed)
        total, moved, done = 0.0, 0.0, False
        while not done:
            (action,) = session.run(["action"], {"obs": obs[None].astype(np.float32)})
            moved += float(np.abs(action[0] * d_max).sum())  # metres flown, summed over axes
            obs, reward, terminated, truncated, _ = env.step(action[0])
            total += float(reward)
            done = terminated or truncated
        print(f"seed {seed}: return {total!r} over {env.cfg.T} steps, {moved:.0f} m flown")


if __name__ == "__main__":
    main()
