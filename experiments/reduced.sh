#!/usr/bin/env bash
# The runs behind docs/results.md, at the scales that fit one 2-core machine (about 5 hours in
# all with 2 workers). Each line runs one experiment into $OUT/<name>, or only re-aggregates it
# when its runs are finished, and exports its per-run metrics, summary.csv, paired.csv and the
# report's figures to docs/results/raw/<folder>. Usage: OUT=sweeps bash experiments/reduced.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-sweeps}
W=${WORKERS:-2}
RAW=docs/results/raw
R=(--episodes 40 --set env.T=100 --set explore.K_w=10 --workers "$W" --eval-episodes 0)
S3=(--seeds 3 "${R[@]}")

# Appendix A planners, full scale (one worker: its wall_s is one run at a time)
hbrl sweep experiments/planners.toml --workers 1 --eval-episodes 0 --reference-episodes 0 \
  --out "$OUT/planners" --baseline explore.planner=pathmi --baseline explore.planner=lawnmower \
  --metric final_reward --metric belief_corr_final --metric mean_var \
  --metric wall_s_per_episode --export "$RAW/planners-full"
# Appendix A planner timings: one episode of every planner per round, the order rotated, so that
# every planner runs under the same load; per-round ratios against the lawnmower
HBRL_NUM_THREADS=1 python3 - <<'PY'
import statistics
import time

from hbrl.sweeps.experiment import load_experiment
from hbrl.results.metrics import ratio_stats
from hbrl.oracle import planner_returns
from hbrl.planners import make_planner

specs = {s.overrides["explore.planner"]: s for s in
         load_experiment("experiments/planners.toml").runs() if s.seed == 0}
names = list(specs)
t = {n: [] for n in names}
for rnd in range(10):
    for n in names[rnd % len(names):] + names[:rnd % len(names)]:
        cfg = specs[n].config
        t0 = time.perf_counter()
        planner_returns(cfg, rnd, make_planner(n, seed=rnd, config=cfg.explore), 1)
        t[n].append(time.perf_counter() - t0)
for n in names:
    r = ratio_stats(t[n], t["lawnmower"])
    print(f"{n}: median {statistics.median(t[n]):.3f} s/episode; vs lawnmower "
          f"{r['ratio_pct']:+.1f}% [{r['ratio_ci_low_pct']:+.1f}, {r['ratio_ci_high_pct']:+.1f}], "
          f"slower in {r['wins']}/{len(t[n])}, sign p = {r['sign_p']:.3g}")
PY
# methods and transfer channels: paper scale, HBRL and pure SAC, 3 seeds
hbrl sweep experiments/methods.toml --methods hbrl,sac --seeds 3 --workers "$W" --eval-episodes 0 \
  --out "$OUT/methods_paper" --baseline sac --metric final_reward --metric convergence_episode \
  --export "$RAW/methods-paper-hbrl-sac"
# methods and transfer channels: reduced, all six methods with 5 seeds, HBRL and SAC with 8
hbrl sweep experiments/methods.toml --seeds 5 "${R[@]}" --out "$OUT/methods" --no-report
hbrl sweep experiments/methods.toml --methods hbrl,sac --seeds 8 "${R[@]}" --out "$OUT/methods" \
  --no-report
hbrl sweep experiments/methods.toml --seeds 8 "${R[@]}" --out "$OUT/methods" --no-run \
  --baseline sac --metric final_reward --metric convergence_episode \
  --export "$RAW/methods-T100-K40-Kw10"
hbrl sweep experiments/decay.toml "${S3[@]}" --out "$OUT/decay" --baseline env.gamma_v=0.0 \
  --metric final_reward --metric mean_var \
  --export "$RAW/decay-T100-K40-Kw10"
hbrl sweep experiments/horizon.toml "${S3[@]}" --grid 'env.L=[1, 5]' --out "$OUT/horizon" \
  --baseline env.L=1 --export "$RAW/horizon-T100-K40-Kw10-L1-5"
hbrl sweep experiments/warm_start.toml --seeds 3 --episodes 60 --set env.T=100 --workers "$W" \
  --eval-episodes 0 --out "$OUT/warm_start" --baseline explore.K_w=10 \
  --export "$RAW/warm_start-T100-K60"
hbrl sweep experiments/fleet.toml "${S3[@]}" --out "$OUT/fleet" --baseline env.N=2 \
  --metric final_reward --metric final_service --metric final_overlap \
  --export "$RAW/fleet-T100-K40-Kw10"
hbrl sweep experiments/overlap.toml "${S3[@]}" --grid env.overlap=high --out "$OUT/overlap" \
  --baseline env.overlap_penalty=none --baseline env.overlap_penalty=fixed \
  --metric final_reward --metric final_service --metric final_overlap \
  --export "$RAW/overlap-high-T100-K40-Kw10"
hbrl sweep experiments/overlap_small.toml --workers "$W" --eval-episodes 0 --out "$OUT/overlap_small" \
  --baseline env.overlap_penalty=none --baseline env.overlap_penalty=fixed \
  --metric final_reward --metric final_service --metric final_overlap \
  --export "$RAW/overlap_small-K40-Kw10"
hbrl sweep experiments/p_loss.toml "${S3[@]}" --grid 'train.p_loss=[0.0, 0.4, 0.8]' \
  --out "$OUT/p_loss" --baseline train.p_loss=0.0 --baseline sac --export "$RAW/p_loss-T100-K40-Kw10"
hbrl sweep experiments/weights.toml "${S3[@]}" --grid 'env.w2=[0.0, 0.2, 0.5, 0.8]' \
  --grid env.w3=1.0 --out "$OUT/weights" --baseline env.w2=0.5 --metric final_reward \
  --metric final_service --metric mean_var --export "$RAW/weights-T100-K40-Kw10"

# The ratio tables of docs/results.md, from the exported folders alone (no run folder needed):
# geometric-mean ratio with its 95% interval, wins, sign test, and the difference with its MDE
P=(python3 experiments/paired_from_raw.py)
"${P[@]}" "$RAW/planners-full" --baseline planner=pathmi --baseline planner=lawnmower \
  --baseline planner=ucb --baseline planner=random \
  --baseline planner=oracle --summary --metric final_reward --metric belief_corr_final \
  --metric mean_var --metric wall_s_per_episode --check
"${P[@]}" "$RAW/methods-paper-hbrl-sac" --baseline sac --metric final_reward \
  --metric convergence_episode --check
"${P[@]}" "$RAW/methods-T100-K40-Kw10" --baseline sac --metric final_reward \
  --metric convergence_episode --check
"${P[@]}" "$RAW/methods-T100-K40-Kw10" --baseline belief_only --baseline buffer_only \
  --baseline lgcp
"${P[@]}" "$RAW/decay-T100-K40-Kw10" --baseline gamma_v=0.0 --metric final_reward \
  --metric mean_var --check
"${P[@]}" "$RAW/horizon-T100-K40-Kw10-L1-5" --baseline L=1 --check
"${P[@]}" "$RAW/warm_start-T100-K60" --baseline K_w=10 --check
"${P[@]}" "$RAW/fleet-T100-K40-Kw10" --baseline N=2 --check
"${P[@]}" "$RAW/overlap-high-T100-K40-Kw10" --baseline overlap_penalty=none --check
"${P[@]}" "$RAW/overlap_small-K40-Kw10" --baseline overlap_penalty=none \
  --baseline overlap_penalty=fixed --check
"${P[@]}" "$RAW/p_loss-T100-K40-Kw10" --baseline p_loss=0.0 --baseline sac --check
"${P[@]}" "$RAW/weights-T100-K40-Kw10" --baseline w2=0.5 --metric final_reward \
  --metric final_service --check
