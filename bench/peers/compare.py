"""clothsim beside NVIDIA Newton, timed in one run (the method: bench/peers/__init__.py).

    pip install -e '.[peers]'                                  # brings newton (never needed by `make test`)
    python -m bench.peers --device cpu                         # batch 1 and 8 -> results/bench-peers.md
    python -m bench.peers --device cuda --batch 1 1024 4096 --budget-s 420
"""

import argparse
import os
import sys
import time
from pathlib import Path

import warp as wp

from bench.peers import report, timing
from bench.peers.rows import newton_setups
from bench.provenance import write_results
from clothsim.config import SimConfig

ROOT = Path(__file__).resolve().parents[2]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--batch", type=int, nargs="+", default=None, help="default: 1 8 (cpu), 1 1024 4096 (cuda)")
    parser.add_argument("--repeats", type=int, default=3, help="timings per row; the median is reported")
    parser.add_argument("--steps", type=int, default=None, help="control steps per episode (default: all 37)")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads per row (default: all cores)")
    parser.add_argument("--quality-episodes", type=int, default=8, help="episodes per row the metrics cover")
    parser.add_argument("--only", nargs="+", default=None,
                        help="Newton setups by index into the list (default: all of them)")
    parser.add_argument("--budget-s", type=float, default=None, help="skip what would start after this many seconds")
    parser.add_argument("--row-budget-s", type=float, default=None,
                        help="repeat a row only while its timings add up to less than this (slow rows: fewer repeats)")
    parser.add_argument("--max-row-s", type=float, default=None,
                        help="stop a row's repeat after this many seconds (its rate and metrics cover the steps done)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench-peers.md")
    args = parser.parse_args(argv)
    cuda = args.device != "cpu"
    args.batch = args.batch or ([1, 1024, 4096] if cuda else [1, 8])
    args.threads = args.threads or (1 if cuda else os.cpu_count() or 1)
    if min(args.batch) < 1 or args.repeats < 1 or args.threads < 1 or args.quality_episodes < 1:
        parser.error("--batch, --repeats, --threads and --quality-episodes must be positive")
    if args.steps is not None and not 1 <= args.steps <= SimConfig().num_actions:
        parser.error(f"--steps must be in 1..{SimConfig().num_actions}")
    if cuda and args.threads > 1:
        parser.error("--threads splits a batch over CPU cores; on cuda raise --batch instead")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if report.newton_version() == "not installed":
        print("error: newton is not installed: pip install -e '.[peers]'", file=sys.stderr)
        return 2
    wp.config.quiet = True
    wp.init()
    device = "cpu" if args.device == "cpu" else args.device
    if device != "cpu" and wp.get_cuda_device_count() == 0:
        print(f"error: device '{args.device}' does not exist: no CUDA device visible", file=sys.stderr)
        return 2
    setups = newton_setups()
    if args.only is not None:
        try:
            setups = [setups[int(i)] for i in args.only]
        except (ValueError, IndexError):
            print(f"error: --only takes indices 0..{len(setups) - 1}", file=sys.stderr)
            return 2
    batches = f"batch {' / '.join(map(str, args.batch))}"
    if args.only is not None:  # a call for other rows at the same batch is another section, not a replacement
        batches += f", rows {' '.join(args.only)}"
    clock, results, body = time.perf_counter(), [], ""

    def write(rows: list[dict]) -> str:  # after every build and timed repeat: a killed run keeps what it measured
        body = report.render(rows)
        write_results(args.out, report.preamble(SimConfig()), device, [batches], body, argv)
        return body

    def measure(stop: timing.StopOnTerm) -> None:
        nonlocal results, body
        for batch in args.batch:
            if stop.requested.is_set():
                break
            print(f"batch {batch}", flush=True)
            done = list(results)  # the batches before this one
            results += timing.run_rows(batch, setups, device, min(args.threads, batch), args.repeats,
                                args.quality_episodes, args.steps, args.budget_s, clock, row_budget_s=args.row_budget_s,
                                max_row_s=args.max_row_s, log=lambda m: print(m, flush=True),
                                on_progress=lambda rows, done=done: write(done + rows), stop=stop)
            with stop.deferred():
                body = write(results)

    stopped = timing.until_sigterm(measure, f"before the next row was timed: {args.out} holds the rows measured",
                            f"wrote {args.out} (the last row timed over the steps it did)")
    if stopped is not None:
        return stopped
    print(body)
    print(f"wrote {args.out}")
    return 0



if __name__ == "__main__":
    sys.exit(main())
