"""clothsim beside NVIDIA Newton: the same cloth, pinch paths and control step on both engines, timed in one run.

The problem (`Problem`, from clothsim's own config, template and task scripts): the 40 x 40 cloth at 0.00625 m, the
scripted episodes of the three tasks (episode i runs task i % 3, seed 0, as `clothsim.bench` and dataset generation
run them), each control step 0.08 s of 40 substeps, the grasped vertices driven kinematically along the script.
Newton gets the same lumped particle masses, gravity, ground friction, particle radius = half clothsim's collision
distance, its distance constraints where the solver has them (XPBD springs are exactly clothsim's 9,126 pairs), and
the pinch: grasped particles have mass 0 and the ACTIVE flag cleared, and a small kernel writes their position at
every substep (anchor + action x (k + 1) / substeps, clothsim's own float32 path), as Newton's cloth_twist example
drives its kinematic vertices. Newton is z-up: positions map by swapping y and z (a reflection, so lengths, heights
and distances are the same) and are lifted by the particle radius (Newton's particles touch the ground at one radius;
clothsim's at their centre), and mapped back before any metric.

Every row runs whole episodes, recording the frames of its first `--quality-episodes` episodes (a device copy per
control step, on both engines alike), and reports from that same run: env-steps/s (median over `--repeats`: each row
timed once as soon as it is built, the later repeats interleaved row by row so shared-CPU noise hits all alike), the
worst and the 99th-percentile edge strain |l - L| / L over every edge and frame, the closest pair that clothsim's
self-collision must space (material distance >= 2 collision distances) in collision distances, the ground penetration (m
below the ground) and the pinch error (m between a grasped vertex and its scripted position), and the fold drift (in a
fold episode, how far the vertex farthest in material from the pick moved by the end, in cloth sides). A row is valid by
clothsim's own checks and the task's (`verdict`): worst strain < 10 %, closest pair >= 0.75 collision distances,
penetration <= SimConfig.max_penetration, pinch error <= PINCH_TOLERANCE, finite, and each fold's far side left in place
(drift <= MAX_FOLD_DRIFT: a cloth that the pinch drags or flips over whole stretches nothing and passes the rest). Setup
(model build, solver construction, kernel compile, graph capture) is timed apart from stepping.

The results file is rewritten after every build and every timed repeat. SIGTERM (`timeout`) during a timed repeat
stops it after its current step and writes the row over the steps it did (exit 143); during a build it exits at
once. A slow row's step (Style3D at CPU batch 8) takes minutes: give `timeout -k` that margin.
"""
