"""Sweeps: an experiment's runs, from its file to its export.

`experiment` (the experiment file and its expansion into runs, `run_name`), `sweep` (the runs
as records, their aggregates and paired comparisons; it re-exports the public names of the
others), `run` (running the runs, claims, the deadline), `export` (``--export``), `imports`
(``--import``) and `pipeline` (``hbrl sweep`` as one function: check, import, run, aggregate,
compare, report, export).
"""
