"""Studies that answer a modelling question (results in results/studies/): run each from the repository root as
`python -m experiments.<name>`; layout-cmp.toml is the config of the prior-token layout comparison (its header has the
commands)."""
