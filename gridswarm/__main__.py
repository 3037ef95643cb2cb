"""``python -m gridswarm`` and the ``gridswarm`` console script: the command of gridswarm/app/cli/.

Imported from here, so that a Ctrl-C while its modules still load (numpy, scipy, zenoh: a second
or more on a small machine) ends with "interrupted" and status 130, not a traceback."""

import sys


def main() -> int:
    try:
        from gridswarm.app.cli import main as cli
    except KeyboardInterrupt:
        print("gridswarm: interrupted", file=sys.stderr)
        return 130
    return cli()


if __name__ == "__main__":
    sys.exit(main())
