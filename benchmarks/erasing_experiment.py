"""The whiteboard-erasing experiment (seed 001 §2.6, Fig. 2.7) in MJX: writes the table and figure.

Five demonstrations are recorded in simulation (high-gain replays of wiping
trajectories with varied start, speed and pressing depth; forces from the joint
torques), transferred to test scenes whose eraser is held 0-5 cm higher in the
gripper and whose board is raised or lowered, and executed by the kinematic
baseline and the learned variable-impedance controller, all episodes of both
controllers in one batched MJX program.

    python benchmarks/erasing_experiment.py [--quick] [--out benchmarks/results/force]

Outputs: ``erasing.md`` (table), ``erasing.json`` (every episode), ``erasing.png``
(force and erased fraction over time for both controllers).  Same as
``tpsn-jax erase``.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from tpsn_jax.sim import erasing_experiment  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="8 test scenes instead of 24")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                      "results", "force"))
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    summary = erasing_experiment.run_experiment("quick" if args.quick else "full", args.out,
                                     progress=lambda s: print("  " + s, flush=True))
    print(f"finished in {time.perf_counter() - t0:.0f} s")
    print(erasing_experiment.table_markdown(summary))


if __name__ == "__main__":
    main()
