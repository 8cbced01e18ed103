"""The jobs, one per command: `simulate` (one rollout), `sweep` (a grid of cases), `tune`
(gradient tuning and its baselines), `bench` (throughput), `replay` (re-run sweep cells),
`fidelity` (replica decisions one at a time). They read config files, run the simulation and
write outputs; the CLI (`hoap2_mjx.cli`) calls them."""
