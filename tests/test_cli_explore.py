"""`hbrl explore` end to end on the small preset; the buffer file and its validating loader."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from conftest import rewrite_npz
from hbrl.config import Config
from hbrl.storage import buffer
from hbrl.storage.io import METRIC_COLUMNS, read_metrics

pytestmark = pytest.mark.slow  # every test here trains or starts a process


def hbrl(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "hbrl.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=900)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def explored(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("explore") / "buffer.npz"
    r = hbrl("explore", "--preset", "small", "--episodes", "3", "--seed", "7", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "Phase 1 summary" in r.stdout
    return out


def test_explore_writes_buffer_metrics_and_config(explored: Path) -> None:
    cfg = Config.load(explored.with_name("buffer.config.toml"))
    assert cfg.preset_name == "small" and cfg.env.scenario_seed == 7
    buf = buffer.load(explored, cfg)
    T, N = cfg.env.T, cfg.env.N
    assert len(buf) == 3 * T
    assert buf.obs.shape == (3 * T, 3 * N + 4) and buf.actions.shape == (3 * T, 2 * N)
    assert buf.dones.sum() == 3 and buf.dones[T - 1] and not buf.dones[T - 2]
    np.testing.assert_array_equal(buf.obs[1:T], buf.next_obs[: T - 1])  # consecutive states
    np.testing.assert_allclose(buf.episode_rewards, [buf.rewards[k * T:(k + 1) * T].sum()
                                                     for k in range(3)])
    assert (buf.belief["var"] >= cfg.env.sigma2_min).all()
    rows = read_metrics(explored.with_name("buffer.metrics.csv"))
    # B* is the belief at the end of the last episode: its count sums are that episode's service
    assert buf.belief["counts"].sum() == pytest.approx(rows[-1]["service"])
    assert buf.belief["exposure"].max() <= T
    assert [r["episode"] for r in rows] == [1, 2, 3]
    assert all(r["phase"] == "explore" for r in rows)
    assert set(METRIC_COLUMNS) <= set(rows[0])
    np.testing.assert_allclose([r["reward"] for r in rows], buf.episode_rewards)
    assert all(0.0 < r["belief_corr"] <= 1.0 for r in rows)


def test_explore_is_bit_reproducible(explored: Path, tmp_path: Path) -> None:
    again = tmp_path / "again.npz"
    other = tmp_path / "other.npz"
    assert hbrl("explore", "--preset", "small", "--episodes", "3", "--seed", "7",
                "--out", str(again)).returncode == 0
    assert sha(again) == sha(explored)
    assert hbrl("explore", "--preset", "small", "--episodes", "3", "--seed", "8",
                "--out", str(other)).returncode == 0
    assert sha(other) != sha(explored)


@pytest.mark.parametrize("planner", ["ucb", "lawnmower", "random"])
def test_explore_with_each_planner(planner: str, tmp_path: Path) -> None:
    out = tmp_path / "b.npz"
    r = hbrl("explore", "--preset", "small", "--episodes", "1", "--planner", planner,
             "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert len(buffer.load(out)) == 50


def test_buffer_round_trip(explored: Path, tmp_path: Path) -> None:
    buf = buffer.load(explored)
    copy = tmp_path / "copy.npz"
    buffer.save(copy, buf)
    back = buffer.load(copy)
    for key in ("obs", "actions", "rewards", "next_obs", "dones", "episode_rewards"):
        np.testing.assert_array_equal(getattr(back, key), getattr(buf, key))
    for key, v in buf.belief.items():
        np.testing.assert_array_equal(back.belief[key], v)
    assert back.config == buf.config


def test_loader_names_what_is_wrong(explored: Path, tmp_path: Path) -> None:
    with np.load(explored, allow_pickle=False) as npz:
        obs = npz["obs"]
        rewards = npz["rewards"]
    cases = {
        "missing keys": rewrite_npz(explored, tmp_path / "a.npz", dones=None),
        "obs: expected shape": rewrite_npz(explored, tmp_path / "b.npz", obs=obs[:, :5]),
        "rewards: holds NaN": rewrite_npz(explored, tmp_path / "c.npz",
                                       rewards=np.where(np.arange(rewards.size) == 3, np.nan,
                                                        rewards)),
        "dones: expected dtype": rewrite_npz(explored, tmp_path / "d.npz",
                                          dones=np.zeros(rewards.size)),
        "pickled": rewrite_npz(explored, tmp_path / "e.npz",
                            obs=np.array([{"x": 1}] * 3, dtype=object)),
    }
    (tmp_path / "f.npz").write_bytes(b"not a zip at all")
    cases["not a readable .npz"] = tmp_path / "f.npz"
    trunc = tmp_path / "g.npz"
    trunc.write_bytes(explored.read_bytes()[:500])
    cases["not a readable"] = trunc
    empty = tmp_path / "h.npz"
    with zipfile.ZipFile(empty, "w"):
        pass
    cases["missing keys "] = empty
    for msg, path in cases.items():
        with pytest.raises(buffer.BufferFileError, match=msg.strip()) as info:
            buffer.load(path)
        assert str(path) in str(info.value)
    other = Config.preset("small").override({"env": {"N": 3}})
    with pytest.raises(buffer.BufferFileError, match="N"):
        buffer.load(explored, other)


def test_bad_input_exits_2_with_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[env]\nr_c = 1.0\n")
    for args, needle in [
        (("explore", "--preset", "nope"), "preset"),
        (("explore", "--episodes", "0"), "--episodes"),
        (("explore", "--config", str(bad)), "env.r_c"),
        (("explore", "--config", str(tmp_path / "missing.toml")), "missing.toml"),
        (("explore", "--planner", "greedy", "--preset", "small"), "explore.planner"),
    ]:
        r = hbrl(*args, "--out", str(tmp_path / "x.npz"))
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (args, r.stderr)
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "x.npz").exists()


def test_the_rust_path_starts_without_scipy() -> None:
    """SciPy serves the NumPy reference only: the CLI, Phase 1 and the env on the Rust backend
    import without it (it costs about 0.15 s of every command's start)."""
    code = ("import sys, hbrl.cli, hbrl.training.explore, hbrl.envs.env, hbrl.planners, hbrl.storage.buffer\n"
            "from hbrl.model.belief import LGCPBelief\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
