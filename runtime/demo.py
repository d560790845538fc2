"""``make demo``: a full simulated stance session (Protocols A and B, 8 TOIs), recorded and
scored (``exolab score``: metrics, tables, figures, report); then the science-core checks on
the shared reference data.

Environment: ``EXOLAB_DEMO_SPEED`` (default ``max``), ``EXOLAB_DEMO_TRIAL_S`` (override the
60 s trials, e.g. for a quick look), ``EXOLAB_DEMO_OUT`` (default ``out/demo``).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from replay.score import score_session
from runtime.commands.score import trial_table
from runtime.session import RunOptions, main_echo, run_session


def main() -> int:
    speed_env = os.environ.get("EXOLAB_DEMO_SPEED", "max")
    speed: float | str = speed_env if speed_env == "max" else float(speed_env)
    trial_s = os.environ.get("EXOLAB_DEMO_TRIAL_S")
    out = Path(os.environ.get("EXOLAB_DEMO_OUT", "out/demo"))
    t0 = time.monotonic()
    result = run_session(RunOptions(subject="S01", gait="stance", protocols="A,B", twin=True,
                                    speed=speed, seed=1, yes=True, out=out,
                                    trial_seconds=float(trial_s) if trial_s else None,
                                    echo=main_echo))
    wall = time.monotonic() - t0
    print(f"\nsession file: {result.path} ({wall:.0f} s wall)")
    print("messages per stream: " + ", ".join(f"{k} {v}" for k, v in sorted(result.counts.items())))
    t0 = time.monotonic()
    scored = score_session(result.path, out / "score")
    print(f"\nscored in {time.monotonic() - t0:.1f} s (`exolab score {result.path} --out "
          f"{out / 'score'}`):")
    print(trial_table(scored.rows))
    for t in scored.metrics["trials"]:
        for name, why in t["not_computed"].items():
            print(f"  trial {t['index']} TOI {t['toi']}: {name} not computed: {why}")
    print("\nscience core on the shared reference data:")
    from runtime import demo_science

    demo_science.main()
    print(f"\nmetrics: {scored.metrics_path}")
    print(f"report:  {scored.report_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
