"""Experiments over many training runs, as plans of subprocesses (collect, train, evaluate).

``compare``: methods x MJX tasks x seeds, the paper's Table II; ``robustness``: those runs under
perturbations, Table III; ``sweep``: grids of config overrides; ``runner``: the subprocesses and
SIGTERM forwarding they share. Their command lines are the scripts in launch/; statistics are in
`vdp_jax.eval.stats`, tables and figures in `vdp_jax.eval.report`.
"""
