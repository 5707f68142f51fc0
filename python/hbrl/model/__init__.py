"""The model: the world the fleet flies over and what it knows of it.

`grid` (cells, subregions, the operational grid G, sensing footprints), `demand` (the ground-truth
demand field rho and its cell averages rho_bar) and `belief` (the LGCP belief, `LGCPBelief`, over
the Rust core in `hbrl._core`; its NumPy reference is `hbrl.reference.belief`). Nothing here
imports the environments, the planners or training. `hbrl.belief` is the SPEC's stable name of
`hbrl.model.belief`.
"""
