"""Results: run records and what is computed from them.

`runs` (the run record, from a run folder or an exported CSV), `metrics` (one function per
per-run metric), `stats` (statistics over seeds, paired comparisons, rliable aggregates),
`metric_registry` (every metric by name), `comparison` (seed pairing, alignment, targets,
statistics and aggregates over run records), `evaluation` (the deterministic evaluation
episodes of ``hbrl evaluate``), `report`, `figures` and `tables` (the report, its figures, the
console and Markdown tables), `staged`, `warmstart_goals` and `takeover_goals` (the studies'
status and goals, scored from an exported folder).
"""
