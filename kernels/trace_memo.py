"""Taichi's tracing of a kernel, with its repeated look-ups done once.

Taichi turns a kernel into its IR by walking the Python AST of the kernel and of every
``ti.func`` it calls, at every call site (a function called from ten places is walked ten
times). Two steps of that walk redo the same work each time, and neither depends on the call:

- finding the function's source: ``inspect.getsourcelines`` (which tokenises the function's
  block) and ``textwrap.fill`` of each of its lines, before the source is parsed;
- for every AST node, the position text Taichi attaches to the node's IR for its error
  messages: the file, line and the source line underlined, formatted by a new
  ``textwrap.TextWrapper``.

:func:`install` memoises both, for the process: a function object's source lines, a line's
filled text, and a node's position text, keyed by what the text is made of (the file, the
function, its first line and indentation, the node's kind and its start and end positions).
The strings are the ones Taichi makes, so the IR, its offline-cache keys and the error
messages are unchanged (``tests/test_runtime.py`` checks both); what changes is the time a
process takes to trace: about a sixth of loading the robot-parallel driver's kernels from
the cache (``benchmarks/README.md``, "Compile cost").

It patches three names of Taichi 1.7's frontend (``kernel_impl.getsourcelines``,
``kernel_impl.textwrap`` and ``ASTTransformerContext.get_pos_info``), so it installs only for
that version, when :func:`lmms.kernels.runtime.ensure_init` first runs (never at import),
and not at all when the environment sets ``LMMS_TAICHI_TRACE_MEMO=0``.
"""

from __future__ import annotations

import ast
import os
import textwrap
import types

import taichi as ti

_installed = False


def supported() -> bool:
    """Is this Taichi the version whose frontend :func:`install` knows (1.7.x)?"""
    return tuple(ti.__version__[:2]) == (1, 7)


def install() -> bool:
    """Memoise Taichi's source look-ups and position texts (module docstring), once per
    process; returns whether the memo is in place."""
    global _installed
    if _installed:
        return True
    if os.environ.get("LMMS_TAICHI_TRACE_MEMO") == "0" or not supported():
        return False
    import taichi.lang.ast.ast_transformer_utils as utils
    import taichi.lang.kernel_impl as kernel_impl

    source_lines = kernel_impl.getsourcelines
    sources: dict = {}

    def getsourcelines(func):
        got = sources.get(func)
        if got is None:
            got = sources[func] = source_lines(func)
        return list(got[0]), got[1]

    filled: dict = {}

    def fill(line, tabsize=4, width=9999):
        key = (line, tabsize, width)
        got = filled.get(key)
        if got is None:
            got = filled[key] = textwrap.fill(line, tabsize=tabsize, width=width)
        return got

    position = utils.ASTTransformerContext.get_pos_info
    positions: dict = {}

    def get_pos_info(self, node):
        # what Taichi's text is made of: the source (file, function, offset, indentation)
        # and the node's kind and span; a compound statement's text stops at its body
        body = getattr(node, "body", None)
        first = body[0].lineno if isinstance(body, list) and body and isinstance(
            body[0], ast.AST) else None
        key = (self.file, self.func.func, self.lineno_offset, self.indent,
               type(node), node.lineno, node.end_lineno, node.col_offset, node.end_col_offset,
               first)
        got = positions.get(key)
        if got is None:
            got = positions[key] = position(self, node)
        return got

    kernel_impl.getsourcelines = getsourcelines
    kernel_impl.textwrap = types.SimpleNamespace(fill=fill, dedent=textwrap.dedent)
    utils.ASTTransformerContext.get_pos_info = get_pos_info
    _installed = True
    return True
