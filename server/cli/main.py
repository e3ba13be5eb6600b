"""The entry point of the `vmc` console script."""

from __future__ import annotations

import logging
import sys
from collections.abc import Sequence

from pydantic import ValidationError

from server.cli.parser import build_parser
from server.settings import UnsafeBindError


def main(argv: Sequence[str] | None = None) -> int:
    """Parse `argv` (default: the process's), run the verb; a refused input prints `vmc: error: ...` and gives 2."""
    from server.errors import ServiceError

    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(name)s %(message)s"
    )
    if not args.verbose:
        logging.getLogger("alembic").setLevel(logging.WARNING)
    try:
        return int(args.func(args))
    except (ValidationError, UnsafeBindError, ServiceError) as exc:
        print(f"vmc: error: {exc}", file=sys.stderr)
        return 2
