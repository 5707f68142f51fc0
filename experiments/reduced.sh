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

# Appendix A planners, full scale
hbrl sweep experiments/planners.toml --workers "$W" --eval-episodes 0 --out "$OUT/planners" \
  --baseline explore.planner=lawnmower --baseline explore.planner=pathmi \
  --metric belief_corr_final --metric wall_s_per_episode \
  --metric mean_var --export "$RAW/planners-full"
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
