"""Training: Stage I behaviour cloning (bc), Stage II offline SAC-BC (sac_bc) with its rewards and
counterfactual critic targets, the whole run in one command (pipeline) and the run's files
(run_files)."""
