"""One line for a command-line or YAML mistake that jsonargparse reports as a union report.

A misspelled ``--model.init_args.sampling_stepz=3`` (or the same key in a stacked YAML), a preset
name typo or a value of the wrong type reaches jsonargparse, which prints the whole usage (some 50
lines) and then a report of every union member it tried::

    Parser key "model":
      Does not validate against any of the Union subtypes
      ...
      Errors:
        - Problem with given class_path 'drivelaw.lit.video.VideoWorldModel':
            Option 'sampling_stepz' is not accepted
        - Expected a <class 'NoneType'>

:func:`short_parse_error` keeps what a user needs: the full key, what was wrong with it, and the
fix (the nearest option names, or the command that lists them).
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import re
from collections.abc import Iterable

from drivelaw.commands.class_paths import import_class
from drivelaw.errors import one_line

_CLASS_PROBLEM = re.compile(r"Problem with given class_path '([^']+)':\s*(.*)", re.S)
_NOT_ACCEPTED = re.compile(r"Option '([^']+)' is not accepted")
_NESTED_KEY = re.compile(r'Parser key "([^"]+)":\s*(.*)', re.S)
_UNRECOGNIZED = re.compile(r"unrecognized arguments: (.*)")
_NOT_ACCEPTED_TOP = re.compile(r"Subcommand '([^']+)' does not accept option '([^']+)'")
_NO_ATTRIBUTE = re.compile(r"module '([^']+)' has no attribute '([^']+)'")


def class_options(class_path: str) -> list[str]:
    """The ``__init__`` parameter names of ``class_path``, with its bases' while an ``__init__``
    passes ``**kwargs`` on (as jsonargparse resolves them); empty when it cannot be imported."""
    cls = import_class(class_path)
    if cls is None:
        return []
    names: list[str] = []
    for base in cls.__mro__:
        if "__init__" not in vars(base):
            continue
        try:
            parameters = inspect.signature(base.__init__).parameters.values()
        except (TypeError, ValueError):
            break
        names += [p.name for p in parameters if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
        if not any(p.kind is p.VAR_KEYWORD for p in parameters):
            break
    return names


def did_you_mean(name: str, candidates: Iterable[str]) -> str:
    """``"; did you mean X?"`` for the closest candidate names, or ``""``."""
    close = difflib.get_close_matches(name, list(candidates), n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(close)}?" if close else ""


def _reasons(report: str) -> list[str]:
    """The ``- <reason>`` items of a union report, each with its deeper-indented lines joined."""
    items: list[list[str]] = []
    for line in report.splitlines():
        stripped = line.strip()
        if re.match(r"^ {2,4}- ", line):
            items.append([stripped[2:]])
        elif items and line.startswith("      ") and stripped:
            items[-1].append(stripped)
    return [" ".join(parts) for parts in items if not parts[0].startswith("Expected a <class 'NoneType'>")]


def short_parse_error(message: str, command: str, options: Iterable[str] = ()) -> str:
    """One line for jsonargparse's ``message``; ``options`` are the command's option strings
    (``--trainer.max_steps``, ...), used to suggest a spelling for an unrecognized one."""
    text = message.strip()
    unrecognized = _UNRECOGNIZED.match(text)
    if unrecognized:
        wrong = unrecognized.group(1).split()
        hints = "".join(did_you_mean(arg.split("=", 1)[0], options) for arg in wrong if arg.startswith("--"))
        return f"unrecognized arguments: {' '.join(wrong)}{hints} (drivelaw {command} --help lists the options)"
    top = _NOT_ACCEPTED_TOP.match(text)
    if top:
        key = top.group(2)
        hint = did_you_mean("--" + key, options)
        return f"{key} is not an option of drivelaw {command}{hint.replace('--', '')} (drivelaw {command} --help lists the options)"
    outer = _NESTED_KEY.match(text)
    if not outer:
        return one_line(text)
    key, rest = outer.groups()
    for reason in _reasons(rest):
        problem = _CLASS_PROBLEM.match(reason)
        if not problem:
            continue
        class_path, detail = problem.groups()
        short = class_path.rpartition(".")[2]
        listing = f"drivelaw {command} --{key}.help {class_path} lists them"
        option = _NOT_ACCEPTED.search(detail)
        if option:
            name = option.group(1)
            return f"{key}.init_args.{name} is not an option of {short}{did_you_mean(name, class_options(class_path))} ({listing})"
        nested = _NESTED_KEY.match(detail)
        if nested:
            return f"{key}.init_args.{nested.group(1)}: {one_line(nested.group(2))} ({listing})"
        missing = _NO_ATTRIBUTE.search(detail)
        if missing:
            module, name = missing.groups()
            names = dir(importlib.import_module(module))
            return f"{key}: {class_path} does not exist (no {name} in {module}{did_you_mean(name, names)})"
        return f"{key} ({class_path}): {one_line(detail)}"
    return f"{key}: {one_line(rest)}"
