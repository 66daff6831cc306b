"""The ``replaybuf`` command: ``replaybuf demo`` and ``replaybuf inspect FILE``.

``replaybuf demo`` collects CartPole into a prioritized vector buffer,
samples and updates priorities, saves the buffer to HDF5, loads it back,
checks it and prints a summary (needs the ``gym`` extra).
``replaybuf inspect FILE`` describes a buffer file: size, lanes, keys,
episode statistics; ``--plot PNG`` draws the episodes (needs the ``plot``
extra). Errors print one line on stderr; a missing or unreadable file
exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["build_parser", "main"]

EXIT_BAD_FILE = 2


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``replaybuf`` command."""
    from replaybuf import __version__

    parser = argparse.ArgumentParser(
        prog="replaybuf", description="Fast, safe experience replay buffers for RL."
    )
    parser.add_argument("--version", action="version", version=f"replaybuf {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    demo = sub.add_parser(
        "demo",
        help="collect CartPole into prioritized replay, sample, save, reload, check",
        description="Collect CartPole-v1 with parallel environments into a "
        "PrioritizedVectorReplayBuffer, sample and update priorities, save the buffer to "
        "HDF5, load it back, check it and print a summary.",
    )
    demo.add_argument(
        "--steps", type=_positive, default=100_000, help="transitions to collect (default 100000)"
    )
    demo.add_argument("--envs", type=_positive, default=8, help="parallel environments (default 8)")
    demo.add_argument(
        "--seed", type=int, default=0, help="seed of environments and sampler (default 0)"
    )
    demo.add_argument(
        "--buffer-size",
        type=_positive,
        default=None,
        help="buffer capacity (default: 1.25 x steps, so that nothing is overwritten)",
    )
    demo.add_argument(
        "--rounds", type=_positive, default=300, help="sample+update rounds (default 300)"
    )
    demo.add_argument(
        "--batch-size", type=_positive, default=256, help="sample size per round (default 256)"
    )
    demo.add_argument(
        "--out", metavar="PATH", help="keep the HDF5 file here (default: a temporary file)"
    )
    demo.add_argument(
        "--compression", choices=("gzip", "lzf"), default=None, help="HDF5 compression"
    )
    demo.add_argument("--no-progress", action="store_true", help="no progress bar")

    inspect = sub.add_parser(
        "inspect",
        help="describe a saved buffer file",
        description="Describe a buffer saved with save_hdf5: size, lanes, keys with dtypes and "
        "shapes, and the complete episodes' return and length statistics.",
    )
    inspect.add_argument("file", metavar="FILE", help="an HDF5 file written by save_hdf5")
    inspect.add_argument("--plot", metavar="PNG", help="draw episode returns and lengths to PNG")
    return parser


def _error(command: str, message: str) -> None:
    print(f"replaybuf {command}: error: {' '.join(str(message).split())}", file=sys.stderr)


def _inspect(args: argparse.Namespace) -> int:
    from replaybuf import _inspect as ins
    from replaybuf.errors import BufferFileError

    try:
        buf = ins.load(args.file)
    except (BufferFileError, OSError) as exc:
        _error("inspect", str(exc))
        return EXIT_BAD_FILE
    episodes = ins.find_episodes(buf)
    print("\n".join(ins.describe(buf, args.file, episodes)))
    if args.plot:
        try:
            ins.plot(episodes, args.plot, f"{args.file}: {episodes.returns.size} episodes")
        except ModuleNotFoundError as exc:
            _error("inspect", str(exc))
            return 1
        except OSError as exc:
            _error("inspect", f"cannot write {args.plot}: {exc}")
            return 1
        print(f"plot         {args.plot}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``replaybuf`` command; returns the exit status."""
    args = build_parser().parse_args(argv)
    if args.command == "demo":
        from replaybuf import _demo

        return _demo.run(args)
    return _inspect(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
