"""Storage: every file hbrl writes and reads back.

`io` (atomic writes, the metrics and evaluation CSVs), `filecheck` (arrays, torch files and CSVs
checked before they are believed), `buffer` (the warm-start buffer of Phase 1), `rundir` (the run
folder's layout) and `checkpoint` with `checkpoint_checks` (checkpoints and the final model,
weights only, and their checks).
"""
