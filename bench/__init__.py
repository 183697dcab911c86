"""Benchmarks: what the project's speed and simulator figures are measured with (bench/README.md lists them). Run
each from the repository root as a module, `python -m bench.<name>`; the shared helpers are bench/provenance.py
(the results files' one format), bench/synthetic.py and bench/sdpa.py."""
