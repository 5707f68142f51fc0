"""Training: Phase 1 (exploration) and Phase 2 (SAC), cut along Stable-Baselines3's seams.

`explore` (Phase 1, paper Algorithm 1: the one rollout loop and the warm-start buffer), `run`
(``train``: a run started, resumed and finished, Phase 1 inline; `load_policy`), `runners` (the
SAC runner of Algorithm 2), `sac` (`HbrlSAC` and its update rules), `policies` (LayerNorm critics,
feature extractors), `replay` (replay seeding, experience loss, the demo buffer), `wrappers` (each
one job: belief transfer, reward scale, planner proposals, episode statistics), `planner_loop`
(the planner in the loop, built once), `schedules` (callables of the episodes done), `bc`
(behaviour cloning), `callbacks` (per-episode metrics, the divergence watchdog) and `train_eval`
(evaluation during training: the deterministic policy a user deploys).
"""
