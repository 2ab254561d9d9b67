"""Pickles that every numpy reads: the files we write for the NAVSIM ecosystem (logs, submissions).

numpy 2 pickles an array as a call to `numpy._core.multiarray._reconstruct` (and scalars to
`numpy._core.multiarray.scalar`); numpy 1.x, which the official NAVSIM devkit pins, has no `numpy._core` and
cannot open such a file (ModuleNotFoundError). numpy 2 still resolves the numpy-1 paths (`numpy.core.*`) for
unpickling, so writing those names gives one file that numpy 1.x and 2.x both load. This pickler writes every
global whose module is a numpy-2-only path under its numpy-1 name; subclasses add their own aliases.
"""

from __future__ import annotations

import io
import pickle
import pickletools

# numpy-2-only module -> the numpy-1 module that both major versions import.
NUMPY1_MODULES = {
    "numpy._core.multiarray": "numpy.core.multiarray",
    "numpy._core.numeric": "numpy.core.numeric",
    "numpy._core": "numpy.core",
}
PROTOCOL = 4  # STACK_GLOBAL; read by Python >= 3.4 and every numpy


class PortablePickler(pickle._Pickler):
    """Pure-Python pickler (the C one cannot rename globals) writing numpy-1 module paths.

    `aliases` maps an object (class or function) to the (module, name) under which it is written.
    """

    aliases: dict = {}

    def save_global(self, obj, name=None):
        alias = self.aliases.get(obj)
        if alias is None:
            name = name or getattr(obj, "__qualname__", None) or obj.__name__
            module = NUMPY1_MODULES.get(pickle.whichmodule(obj, name))
            if module is None:
                return super().save_global(obj, name)
            alias = (module, name)
        self.save(alias[0])
        self.save(alias[1])
        self.write(pickle.STACK_GLOBAL)
        self.memoize(obj)


def portable_dumps(obj, pickler: type[PortablePickler] = PortablePickler) -> bytes:
    """Pickle `obj` (protocol 4) so that numpy 1.x and 2.x both load it."""
    buffer = io.BytesIO()
    pickler(buffer, protocol=PROTOCOL).dump(obj)
    return buffer.getvalue()


_STRING_OPS = {"SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING", "STRING"}


def pickle_globals(data: bytes) -> set[tuple[str, str]]:
    """Every (module, name) a pickle refers to, read from its opcodes without building anything (for audits).

    A protocol-4 global is STACK_GLOBAL over the two values pushed just before it, often memo references, so
    the pushes and the memo are followed (as strings or placeholders).
    """
    found: set[tuple[str, str]] = set()
    memo: dict = {}
    pushed: list = []
    for op, arg, _ in pickletools.genops(data):
        if op.name == "MEMOIZE":
            memo[len(memo)] = pushed[-1] if pushed else None
        elif op.name in ("PUT", "BINPUT", "LONG_BINPUT"):
            memo[arg] = pushed[-1] if pushed else None
        elif op.name in ("GET", "BINGET", "LONG_BINGET"):
            pushed.append(memo.get(arg))
        elif op.name in _STRING_OPS:
            pushed.append(arg)
        elif op.name == "GLOBAL":
            found.add(tuple(arg.split(" ", 1)))
            pushed.append(None)
        elif op.name == "STACK_GLOBAL":
            found.add((pushed[-2], pushed[-1]))
            pushed.append(None)
        elif op.stack_after:
            pushed.append(None)
    return found
