"""Reference implementations: readable NumPy transcriptions of what the Rust core computes, which
the tests hold the core to (PathMI in `hbrl.reference.pathmi`)."""
