"""Studies that answer a modelling question (results in results/studies/): run each from the repository root as
`python -m experiments.<name>`."""
