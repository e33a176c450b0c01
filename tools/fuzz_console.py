"""The long fuzz run of the console (`make fuzz`): tests/console/test_contract_fuzz.py with large budgets.

Runs the contract fuzzing of every REST route (schemathesis, from the console's OpenAPI document) and the
hostile ingest and stream websocket messages against real consoles on loopback, then prints one summary:
examples run, the statuses seen, 5xx count, links dropped, whether the state stayed consistent, wall time.

Usage::

    .venv/bin/python tools/fuzz_console.py                        # ≥ 20 000 REST examples, ≥ 20 000 ws messages
    .venv/bin/python tools/fuzz_console.py --rest 2000 --ws 2000  # a shorter run

Exit status: 0 when every test passed and the budgets were reached, 1 otherwise (pytest's output says why).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TESTS = "tests/console/test_contract_fuzz.py"


def main(argv: list[str] | None = None) -> int:
    """Run the long fuzz tests and print their summary; the exit status (0: passed and the budgets reached)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rest", type=int, default=20_000, help="REST examples (schemathesis cases), at least")
    parser.add_argument("--ws", type=int, default=20_000,
                        help="hostile websocket messages, at least (half to the ingest, half to the stream)")
    args = parser.parse_args(argv)
    if args.rest < 1 or args.ws < 1:
        parser.error(f"--rest and --ws must be positive, got {args.rest} and {args.ws}")
    ingest_messages = math.ceil(args.ws / 2)
    stream_messages = args.ws - ingest_messages
    with tempfile.TemporaryDirectory(prefix="bevpf_fuzz_") as folder:
        summary = Path(folder) / "summary.jsonl"
        env = dict(os.environ, BEVPF_FUZZ_REST_EXAMPLES=str(args.rest), BEVPF_FUZZ_INGEST_MESSAGES=str(ingest_messages),
                   BEVPF_FUZZ_STREAM_MESSAGES=str(stream_messages), BEVPF_FUZZ_SUMMARY=str(summary))
        started = time.monotonic()
        command = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", TESTS]
        print(f"fuzz: {' '.join(command[2:])} with {args.rest} REST examples, {ingest_messages} ingest and "
              f"{stream_messages} stream messages", flush=True)
        passed = subprocess.run(command, cwd=REPO, env=env, check=False).returncode == 0
        wall_s = time.monotonic() - started
        results = {r["test"]: r for r in map(json.loads, summary.read_text().splitlines())} if summary.exists() else {}
    rest = results.get("REST contract fuzz", {})
    ingest = results.get("ingest websocket fuzz", {})
    stream = results.get("stream websocket fuzz", {})
    ws_messages = ingest.get("messages", 0) + stream.get("messages", 0)
    consistent = passed and rest.get("state_consistent", False) and len(results) == 3
    reached = rest.get("examples", 0) >= args.rest and ws_messages >= args.ws
    print("\n=== console fuzz summary ===")
    print(f"REST examples run:     {rest.get('examples', 0)} over {rest.get('operations', 0)} operations "
          f"(target {args.rest})")
    print(f"REST statuses seen:    {rest.get('statuses', {})}")
    print(f"5xx answers:           {rest.get('server_errors', 'n/a')}")
    print(f"websocket messages:    {ws_messages} (ingest {ingest.get('messages', 0)}, "
          f"stream {stream.get('messages', 0)}; target {args.ws})")
    print(f"ingest refusals:       {ingest.get('refusals', 0)} in {ingest.get('reasons', 0)} reasons; "
          f"frames processed {ingest.get('processed', 0)}")
    print(f"links dropped:         {'0' if ingest and stream else 'n/a (a websocket test failed)'}")
    print(f"state consistent:      {'yes' if consistent else 'no'}")
    print(f"wall time:             {wall_s:.0f} s")
    print(f"result:                {'PASSED' if passed and reached else 'FAILED'}"
          + ("" if reached or not passed else " (budgets not reached)"))
    return 0 if passed and reached else 1


if __name__ == "__main__":
    sys.exit(main())
