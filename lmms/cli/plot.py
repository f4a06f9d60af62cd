"""``lmms plot``: redraw Fig. 1 and Fig. 2 from saved result directories."""

from __future__ import annotations

from pathlib import Path

NAME = "plot"


def add_parser(sub) -> None:
    """Register ``plot`` on ``sub``."""
    pl = sub.add_parser(
        "plot", help="redraw fig1.png and fig2.png from saved results (no simulation)",
        description="Redraw the paper's Fig. 1 and Fig. 2 from result directories (lmms run "
        "or lmms reproduce H<h>/ outputs) or from reproduce output directories, without "
        "simulating.")
    pl.add_argument("results", nargs="+", type=Path, metavar="RESULT_DIR",
                    help="a result directory, or a reproduce output holding H<h>/ ones")
    pl.add_argument("--out", type=Path,
                    help="where to write fig1.png and fig2.png (default: the common parent "
                         "of the result directories, i.e. the reproduce directory)")


def command(args) -> int:
    """``lmms plot``: redraw Fig. 1 and Fig. 2 from saved result directories."""
    from lmms.studies.reproduce import redraw

    for path in redraw(args.results, args.out):
        print(f"wrote {path}")
    return 0
