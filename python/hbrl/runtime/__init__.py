"""Runtime: the processes, threads, machine and memory a command runs with.

`executor` (one process per run with claims and fault handling), `interrupts` (Ctrl-C and
SIGTERM: one way to stop a command, exit code 128 + signal), `threads` (the one place that sets
the Rust pool's and torch's thread counts), `machine` (the machine a run ran on, kept in its
``run.json``) and `resources` (a memory estimate before anything large is allocated).
"""
