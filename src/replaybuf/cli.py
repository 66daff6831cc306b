"""The ``replaybuf`` command: ``replaybuf demo`` and ``replaybuf inspect FILE``.

``replaybuf demo`` collects CartPole into a prioritized vector buffer,
samples and updates priorities, saves the buffer to HDF5 (``--out``,
default ``replaybuf-demo.h5``), loads it back, checks it and prints a
summary ending in the command that inspects the file (needs the ``gym`` extra).
``replaybuf inspect FILE`` describes a buffer file: size, lanes, keys,
episode statistics; ``--plot`` draws returns and lengths per episode and the
priority distribution to a PNG next to the file or at ``--plot-out`` (needs
the ``plot`` extra); ``--drop-unknown`` loads a Tianshou file without its keys
outside replaybuf's allow-list. Errors print one line on stderr; a missing or unreadable file
exits with status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

__all__ = ["build_parser", "main"]

EXIT_BAD_FILE = 2
DEMO_FILE = "replaybuf-demo.h5"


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
        "--out",
        metavar="PATH",
        default=DEMO_FILE,
        help=f"write the buffer's HDF5 file here (default: {DEMO_FILE} in the working folder)",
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
    inspect.add_argument(
        "--drop-unknown",
        action="store_true",
        help="of a file written by Tianshou, leave out the keys that hold values outside "
        "replaybuf's allow-list instead of refusing the file (load_hdf5's drop_unknown)",
    )
    inspect.add_argument(
        "--plot",
        action="store_true",
        help="draw returns and lengths per episode and the priority distribution to a PNG "
        "next to FILE (needs matplotlib)",
    )
    inspect.add_argument(
        "--plot-out", metavar="PNG", help="write the plot here instead (implies --plot)"
    )
    return parser


def _error(command: str, message: str) -> None:
    print(f"replaybuf {command}: error: {' '.join(str(message).split())}", file=sys.stderr)


def _inspect(args: argparse.Namespace) -> int:
    from replaybuf import _inspect as ins
    from replaybuf.errors import BufferFileError

    try:
        buf = ins.load(args.file, drop_unknown=args.drop_unknown)
    except (BufferFileError, OSError) as exc:
        _error("inspect", str(exc))
        return EXIT_BAD_FILE
    episodes = ins.find_episodes(buf)
    print("\n".join(ins.describe(buf, args.file, episodes)))
    if args.plot or args.plot_out:
        out = args.plot_out or ins.plot_path(args.file)
        try:
            ins.plot(
                episodes,
                out,
                f"{args.file}: {episodes.returns.size} episodes",
                priorities=ins.priorities(buf),
            )
        except ModuleNotFoundError as exc:
            _error("inspect", str(exc))
            return 1
        except OSError as exc:
            _error("inspect", f"cannot write {out}: {exc}")
            return 1
        print(f"plot         {out}")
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
