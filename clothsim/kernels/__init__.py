"""Warp kernels of the XPBD cloth solver, one module per part of the solver:

    integrate.py    the substep's prediction (gravity, drag, damping, ground friction, the pinch) and finish
    constraints.py  distance constraints, long-range limits, the strain band (Gauss-Seidel over colours)
    tethers.py      tethers from every free particle to every grasped vertex
    contacts.py     self-collision pushes against the contact candidates (and the settle iterations' variant)
    candidates.py   the candidate lists (dense per-episode grids on the CPU, or one hash grid) and when to rebuild
    counting_grid.py  the candidate lists on CUDA: a counting-sorted cell table of the episodes due for a rebuild
    parallel.py     the CUDA schedule: one launch per stage and colour
    serial.py       the CPU schedule: one launch per control step, one thread per episode

Per substep: predict, Gauss-Seidel over the constraint colours, tethers, strain limiting, the candidate-list rebuilds
that are due, contacts, strain limiting again; per control step, after the last substep, the settle iterations
(positions only: contacts, the strain band over-relaxed, the ground).

The physics lives in `wp.func`s (`predict_particle`, `project_pair`, `tether_particle`, `contact_particle`, ...)
that the two schedules share. On CUDA, one launch per stage and colour parallelises over B x (particles or
constraints of a colour). On the CPU, where Warp runs a launch's threads one after another, the launch overhead of ~30 colour launches per substep
dominated; `control_step_serial` runs one episode's substeps in one thread, visiting particles and constraints in
the same order, so it computes the same numbers, with all of a control step's substeps and candidate rebuilds in
one launch (on per-episode dense grids; a grouped hash grid, whose build is a host call, runs the parallel schedule).
Both take their self-collision candidates from Verlet lists rebuilt when an episode has moved by the skin
(`rebuild_due`): on CUDA from a counting-sorted cell table of the due episodes (`counting_grid`; or
`collect_candidates` from one hash grid over the batch), on the CPU `collect_episode_candidates` from a dense grid
per episode.

All particle arrays are flat over the batch: particle p = b * N + i for episode b, template vertex i. Template
data (constraint adjacency, material coordinates) is shared by every episode and indexed by i.

Every thread writes only particles it owns (its own, or the two of a constraint in a colour class where no two
constraints share a vertex), reading others from the previous buffer. The only atomics are the counting grid's
(cell counts, list appends), whose lists are sorted before use, so results are identical run to run on any device
and do not depend on how many other episodes share the launch (an overflowing list aside, which flags its episode
invalid).
"""

# Every kernel module compiles with these (a wp.func is compiled into each module whose kernels call it). No kernel
# here is differentiated: without the adjoint code a cold compile takes ~5 s instead of ~15 s on the CPU. -O3 on the
# CPU too (Warp's default there is -O2; CUDA builds use -O3): ~4 % off a CPU control step.
MODULE_OPTIONS = {"enable_backward": False, "optimization_level": 3}
