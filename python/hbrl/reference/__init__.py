"""Reference implementations: readable NumPy transcriptions of what the Rust core computes, which
the tests hold the core to: the belief (`hbrl.reference.belief`), the environment's step
(`hbrl.reference.env_step`) and PathMI (`hbrl.reference.pathmi`)."""
