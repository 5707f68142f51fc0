"""The file fuzz benchmark's fast subset (benchmarks/fuzz_files.py): mutated buffers,
checkpoints, replay archives, models, metrics and evaluation CSVs, run records, exports and
rasters fed to the commands that read them; each ends in exit 0 or 2, quietly, with one error
line. The same cases every run (case ``i`` draws from ``random.Random(i)``)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import fuzz_files
from hbrl.runtime.resources import ENV_VAR

# the commands' deliberate warnings ("skipping checkpoint: ...") are one "warning:" line each, as
# a user sees them, not the errors pyproject's filter makes of hbrl's warnings in other tests
pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("default::UserWarning")]

PER_TARGET = 5  #: cases of each target: 30 in all
#: cases the 2,000-case benchmark caught, kept: run.json fields of the wrong type read by
#: ``hbrl evaluate`` (654: ``K_w = ""``, 943: ``method = {}``, 1307: ``K = {...}``), JSON nested
#: 100,000 deep in a sweep's run files read by ``--export`` (1065) and in a resumed run.json
#: (886), a buffer's variances beyond sigma2_max (597) and rewards beyond a step's bound (1479),
#: a raster header numpy's tokenizer cannot read (978), an Adam first moment its second moment
#: does not allow (1076), optimizer states of another dtype (1675, 1794), and two mutations of one
#: checkpoint that broke the harness itself (1351)
REGRESSIONS = (597, 654, 886, 943, 978, 1065, 1076, 1307, 1351, 1479, 1675, 1794)


def subset() -> list[int]:
    """The first `PER_TARGET` cases of each target."""
    picked: dict[str, list[int]] = {t: [] for t in fuzz_files.TARGETS}
    i = 0
    while any(len(v) < PER_TARGET for v in picked.values()):
        t = fuzz_files.target_of(i)
        if len(picked[t]) < PER_TARGET:
            picked[t].append(i)
        i += 1
    return sorted({i for v in picked.values() for i in v} | set(REGRESSIONS))


def test_every_mutated_file_exits_0_or_2_quietly(tmp_path_factory: pytest.TempPathFactory,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ENV_VAR, fuzz_files.MEMORY_LIMIT)
    fx = fuzz_files.prepare(tmp_path_factory.mktemp("fuzz-files"))
    cases = subset()
    results = fuzz_files.fuzz(cases, fx, budget=1800.0)  # a safety net, not asserted
    s = fuzz_files.summary(results)
    assert s["cases"] == len(cases) == PER_TARGET * len(fuzz_files.TARGETS) + len(REGRESSIONS)
    assert not s["failures"], json.dumps(s["failures"][:3], indent=1, default=str)
    assert set(s["by_target"]) == set(fuzz_files.TARGETS)
    assert s["exit_codes"].get("2", 0) >= 10 and s["exit_codes"].get("0", 0) >= 3, s["exit_codes"]
