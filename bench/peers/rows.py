"""The Newton rows of the comparison: clothsim's stiffness as mapped, then tuned as a user would. What each row
reached, and over which episodes it was checked, is in results/bench-peers.md."""

from bench.peers.engines import NewtonSetup


def newton_setups() -> list[NewtonSetup]:
    """The Newton rows; `--only` picks rows by index into this list (their comments say why each exists, the results
    file what it reached)."""
    return [
        NewtonSetup("xpbd", True, name="mapped"),  # 0: diverges (Jacobi sum of ~12 full corrections per particle)
        NewtonSetup("xpbd", True, stretch_ke=10.0, shear_ke=10.0, bend_ke=10.0, name="tuned"),  # 1: stiffest stable
        NewtonSetup("xpbd", False, stretch_ke=10.0, shear_ke=10.0, bend_ke=10.0, name="tuned"),  # 2
        # 3: 10 x the substeps buys ~100 x the stiffness (the Jacobi limit goes as 1 / dt^2)
        NewtonSetup("xpbd", True, substeps=400, stretch_ke=1000.0, shear_ke=1000.0, bend_ke=100.0, name="tuned"),
        NewtonSetup("vbd", False, iterations=10, stretch_ke=1e8, shear_ke=1e8, bend_ke=0.4, name="mapped"),  # 4
        NewtonSetup("vbd", False, iterations=5, stretch_ke=1e4, shear_ke=1e4, bend_ke=0.4, contact_ke=1e5,
                    name="tuned"),  # 5
        NewtonSetup("vbd", True, iterations=5, stretch_ke=1e4, shear_ke=1e4, bend_ke=0.4, contact_ke=1e5,
                    name="tuned"),  # 6
        NewtonSetup("style3d", True, iterations=4, stretch_ke=1e4, shear_ke=1e3, bend_ke=0.4, name="tuned"),  # 7
        # 8: 32 x the substeps for 1,000 x the stiffness: XPBD as stiff as its Jacobi limit allows at a CPU's budget
        NewtonSetup("xpbd", True, substeps=1280, stretch_ke=1e4, shear_ke=1e4, bend_ke=1e3, name="tuned"),
        # 9: Style3D with 10 x the membrane, twice the iterations and row 5's ground contact: stiff enough, but the
        # pinch flips the whole cloth over in the folds
        NewtonSetup("style3d", True, iterations=8, stretch_ke=1e5, shear_ke=1e4, bend_ke=0.4, contact_ke=1e5,
                    name="tuned"),
        # 10: Style3D that folds: a softer membrane (shear as stiff), bending 1e-3 (its Bergou bending scales by
        # 3 / rest area: 0.4 is ~400 x clothsim's at a fold) and 16 iterations
        NewtonSetup("style3d", True, iterations=16, stretch_ke=1e4, shear_ke=1e4, bend_ke=1e-3, contact_ke=1e5,
                    name="soft"),
        # 11: row 10 converged further (64 iterations): the row that passes clothsim's checks
        NewtonSetup("style3d", True, iterations=64, stretch_ke=1e4, shear_ke=1e4, bend_ke=1e-3, contact_ke=1e5,
                    name="soft"),
    ]
