"""The CLI layer: argparse definitions per area, and the one bridge from a Namespace to a typed config.

Each area module has ``register(sub, bench_sub)``. A parser's handler is ``command(module,
config)``: when the command runs it imports ``module``, builds the frozen config dataclass
``config`` from the parsed options (``config_from_args``) and calls ``module.main(config)``.
Nothing past this package sees an ``argparse.Namespace``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib

# Namespace entries that steer the CLI itself, not a command.
CLI_KEYS = frozenset({"func", "command", "bench", "verbose", "models_command", "security"})


def config_from_args(cls: type, args: argparse.Namespace):
    """A ``cls`` (frozen dataclass) from the parsed options; lists become tuples.

    Raises:
        TypeError: an option has no field in ``cls`` (the parser and the config drifted apart).
    """
    names = {f.name for f in dataclasses.fields(cls)}
    given = {k: v for k, v in vars(args).items() if k not in CLI_KEYS}
    unknown = sorted(set(given) - names)
    if unknown:
        raise TypeError(f"{cls.__name__} has no field for the option(s) {unknown}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in given.items()})


class Command:
    """A parser's handler: import ``module``, build its ``config`` class, call ``entry(config)``."""

    def __init__(self, module: str, config: str, entry: str = "main", errors: tuple[str, ...] = ()):
        self.module, self.config, self.entry, self.errors = module, config, entry, errors

    def config_class(self) -> type:
        module_name, _, cls = self.config.rpartition(":")
        return getattr(importlib.import_module(module_name or self.module), cls)

    def __call__(self, args: argparse.Namespace) -> int:
        from nodes.errors import UserError

        config = config_from_args(self.config_class(), args)
        module = importlib.import_module(self.module)
        # Start-up errors a node raises (unreachable router, unusable source) print as one line.
        known = tuple(_error_class(e) for e in self.errors)
        try:
            return int(getattr(module, self.entry)(config) or 0)
        except known as exc:
            raise UserError(str(exc), 1) from None


def _error_class(path: str) -> type:
    module, _, name = path.rpartition(":")
    return getattr(importlib.import_module(module), name)


def command(module: str, config: str, entry: str = "main", errors: tuple[str, ...] = ()) -> Command:
    """The handler for a parser (``config`` is a class name in ``module``, or ``"pkg.mod:Class"``)."""
    return Command(module, config, entry, errors)
