"""MkDocs build hook: fill the generated reference pages from the code (:mod:`lmms.docgen`).

A page holding ``<!-- lmms:scenario-fields -->`` or ``<!-- lmms:cli -->`` gets the scenario
fields (from the dataclasses of ``lmms.scenario`` and their validation) or the command-line
reference (from ``lmms.cli.build_parser()``) in its place, at every build, so these pages
cannot drift from the code.
"""

from __future__ import annotations

import os

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # nothing below imports Taichi


def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 (MkDocs' signature)
    from lmms.docgen import fill

    return fill(markdown)
