"""The `snapseg` command line. Start-up stays light: a subcommand's module is imported only when it
runs (or when its --help is asked for), so `snapseg --help` never imports torch or Lightning.

Each command module exposes ``add_arguments(parser)`` and ``run(args) -> int``, and may expose
``settings(args)``: the stage's resolved settings dataclass (:mod:`snapseg.infra.settings`), printed as YAML by
``--print-config`` (which needs none of the required flags), and ``output_folder(args) -> Path | None``
(default: ``args.out``): the folder the run holds a lock on
(:mod:`snapseg.infra.runlock`), so that a second process writing there is refused. Bad input raises
:class:`snapseg.infra.errors.InputError`, printed as one line with exit status 2; an output that cannot be written
(disk full, folder locked) raises :class:`snapseg.infra.errors.OutputError`, one line with exit status 1.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import sys
from importlib.metadata import PackageNotFoundError, version

from snapseg.infra.atomic import DISK_ERRNOS, remove_temporaries
from snapseg.infra.errors import SnapsegError
from snapseg.infra.progress import configure
from snapseg.infra.runlock import is_launching_rank, locked
from snapseg.infra.settings import HelpFormatter, dump

# name -> (module, one-line help). Stage packages are dispatched to lazily, never imported here.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("snapseg.synth.cli", "generate the built-in synthetic city dataset"),
    "import": ("snapseg.importers.cli", "import a capture (COLMAP, OpenSfM, KITTI), orthophoto or points"),
    "export": ("snapseg.exporters.cli", "write a dataset as COLMAP + images, LAS/LAZ, GeoTIFF"),
    "layout": ("snapseg.app.layout_cli", "lay tiles, splits and queries out along an imported capture"),
    "validate": ("snapseg.app.validate_cli", "check a dataset folder and report the first problem"),
    "rasterize": ("rasterize.cli", "bin labelled points into surface and object rasters"),
    "pretrain": ("pretrain.cli", "contrastive pretraining of the neural mapper"),
    "localize": ("localize.cli", "evaluate single-image localization with a mapper"),
    "map": ("localize.stitch.cli", "stitch the neural maps of many tiles into one large map"),
    "finetune": ("finetune.cli", "train the semantic head on frozen neural maps"),
    "report": ("finetune.report_cli", "rebuild figures and tables from saved fine-tuning outputs"),
    "demo": ("snapseg.app.demo", "run the whole pipeline end to end on the synthetic city"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="snapseg", description="SNAP neural maps: pretrain, rasterize, fine-tune.")
    parser.add_argument("--version", action="version", version=f"snapseg {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_, formatter_class=HelpFormatter)
        if name == command:
            importlib.import_module(module).add_arguments(p)
        noise = p.add_mutually_exclusive_group()
        noise.add_argument("-v", "--verbose", action="count", default=0, help="more messages (debug)")
        noise.add_argument("-q", "--quiet", action="store_true", help="warnings and results only, no progress bars")
    return parser


def _version() -> str:
    try:
        return version("snapseg")
    except PackageNotFoundError:
        return "unknown"


def _output_folder(module, args: argparse.Namespace):
    pick = getattr(module, "output_folder", None)
    return pick(args) if pick is not None else getattr(args, "out", None)


def _relax_required(parser: argparse.ArgumentParser) -> None:
    """--print-config resolves settings only: no required flag (--data, --out, ...) is needed."""
    for action in parser._actions:
        action.required = False
        for sub in getattr(action, "choices", None) or {}:
            if isinstance(action.choices, dict):
                _relax_required(action.choices[sub])


def main(argv: list[str] | None = None) -> int:

    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else None)
    if "--print-config" in argv:
        _relax_required(parser)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    configure(-1 if args.quiet else args.verbose)
    module = importlib.import_module(COMMANDS[args.command][0])
    if getattr(args, "print_config", False):
        try:
            print(dump(module.settings(args)), end="")
        except SnapsegError as e:
            print(f"snapseg {args.command}: error: {e}", file=sys.stderr)
            return e.exit_status
        return 0
    folder = _output_folder(module, args)
    try:
        with locked(folder, " ".join(["snapseg", *argv])) if folder is not None else contextlib.nullcontext():
            if folder is not None and is_launching_rank():
                remove_temporaries(folder)  # half-written files of a killed run: never taken as complete
            return int(module.run(args) or 0)
    except SnapsegError as e:
        if is_launching_rank():  # DDP ranks share one error line: the launching process prints it
            print(f"snapseg {args.command}: error: {e}", file=sys.stderr)
        return e.exit_status
    except OSError as e:
        if e.errno not in DISK_ERRNOS:
            raise
        print(
            f"snapseg {args.command}: error: {e.filename or folder}: could not be written: {e.strerror}",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
