"""The ``flowdec`` command. Each subcommand is a module, imported only when it runs.

A subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``. flowdec's own
training commands are built in; the others (``demo``, ``eval``, ``collect``, and any third-party
one) come from the ``flowdec.commands`` entry-point group, so the library never imports the
benchmark packages itself.

Every subcommand answers a user error with one ``error:`` line and exit code 2: bad option
values fail while the arguments are parsed (typed options, :mod:`flowdec.argtypes`); the
project's errors (:class:`flowdec.FlowDecError`) raised later are caught here; a missing
optional dependency names the extra that brings it.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.metadata
import importlib.util
import os
import sys
from pathlib import Path

from flowdec.errors import FlowDecError

#: Entry-point group of the subcommands (name -> module with add_arguments / run).
ENTRY_POINT_GROUP = "flowdec.commands"
#: The distribution that ships the ``flowdec`` package.
DISTRIBUTION = "flowdec-vln"

#: flowdec's own subcommands (its training scripts).
BUILTIN_COMMANDS: dict[str, str] = {
    "train-codec": "flowdec.training.train_codec",
    "train-flow": "flowdec.training.train_flow",
    "centroids": "flowdec.training.build_centroids",
    "calibrate": "flowdec.training.calibrate",
    "train-dpm": "flowdec.training.train_dpm",
    "fit-veil": "flowdec.training.fit_veil",
    "fit-blend": "flowdec.training.fit_blend",
    "export": "flowdec.backends.export_cli",
}
#: Order of the commands in ``flowdec --help`` (others follow, sorted).
ORDER = ("demo", "eval", "collect", *BUILTIN_COMMANDS, "bag", "video")

#: Optional dependencies -> the extra that installs them.
EXTRAS: dict[str, str] = {
    "miniworld": "harness",
    "gymnasium": "gym",
    "pyglet": "harness",
    "scipy": "harness",
    "PIL": "harness",
    "tqdm": "harness",
    "transformers": "harness",
    "tokenizers": "harness",
    "matplotlib": "plots",
    "ray": "ray",
    "rosbags": "robot",
    "mcap": "robot",
    "onnxruntime": "onnx",
    "onnx": "onnx",
    "onnxscript": "onnx",
}


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: X)`` after an option's help, except where there is no default to show
    (None, False of a flag, an empty list) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        help_text = action.help or ""
        if "%(default)" in help_text or action.default in (None, False, [], argparse.SUPPRESS):
            return help_text
        return super()._get_help_string(action)


def version() -> str:
    """The installed distribution's version (the package's own when it is not installed)."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        import flowdec

        return flowdec.__version__


def commands() -> dict[str, str]:
    """Subcommand name -> module: the built-in ones and the entry-point group's."""
    found: dict[str, str] = {}
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep.value.partition(":")[0])
    found.update(BUILTIN_COMMANDS)
    rank = {name: i for i, name in enumerate(ORDER)}
    return dict(sorted(found.items(), key=lambda kv: (rank.get(kv[0], len(rank)), kv[0])))


def module_summary(module_name: str) -> str:
    """The first line of a module's docstring, read from its file (without importing it when
    its top-level package holds it; else the module's spec, which imports its parents)."""
    top, *rest = module_name.split(".")
    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        return ""
    paths: list[Path] = []
    if spec is not None and spec.submodule_search_locations:
        base = Path(next(iter(spec.submodule_search_locations))).joinpath(*rest)
        paths = [base.with_suffix(".py"), base / "__init__.py"]
    if not any(path.is_file() for path in paths):  # a package mapped from another folder
        try:
            origin = getattr(importlib.util.find_spec(module_name), "origin", None)
        except (ImportError, ValueError):
            origin = None
        paths = [Path(origin)] if origin else []
    for path in paths:
        if path.is_file():
            try:
                doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
            except (OSError, SyntaxError, ValueError):
                return ""
            return doc.strip().splitlines()[0].replace("``", "") if doc.strip() else ""
    return ""


def build_parser(command: str | None = None, *, describe: bool = True) -> argparse.ArgumentParser:
    """The top-level parser; only ``command``'s module is imported to add its arguments.

    Args:
        command: the subcommand whose arguments to add (None: none).
        describe: read every subcommand's one-line help (for ``flowdec --help``).
    """
    parser = argparse.ArgumentParser(prog="flowdec", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"flowdec {version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in commands().items():
        summary = module_summary(module_name) if describe or name == command else ""
        sub_parser = sub.add_parser(
            name,
            help=summary,
            description=summary,
            formatter_class=DefaultsHelpFormatter,
        )
        sub_parser.set_defaults(_module=module_name)
        if name == command:
            importlib.import_module(module_name).add_arguments(sub_parser)
    return parser


def missing_extra(err: ModuleNotFoundError) -> str | None:
    """The install hint for a missing optional dependency, or None for any other module."""
    top = (err.name or "").split(".")[0]
    extra = EXTRAS.get(top)
    if extra is None:
        return None
    return f"needs {top!r}: pip install '{DISTRIBUTION}[{extra}]'"


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # MiniWorld renders headless
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv and not argv[0].startswith("-") else None
    known = commands()
    name = command if command in known else None
    try:
        parser = build_parser(name, describe=name is None)
    except ModuleNotFoundError as err:
        hint = missing_extra(err)
        if hint is None:
            raise
        print(f"flowdec {name}: error: {hint}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(importlib.import_module(args._module).run(args) or 0)
    except FlowDecError as err:
        print(f"flowdec {args.command}: error: {err}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as err:
        hint = missing_extra(err)
        if hint is None:
            raise
        print(f"flowdec {args.command}: error: {hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"flowdec {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
