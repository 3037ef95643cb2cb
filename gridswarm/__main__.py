"""``python -m gridswarm`` and the ``gridswarm`` console script: the command of gridswarm/app/cli/.

Imported from here, so that a Ctrl-C while its modules still load (numpy, scipy, zenoh: a second
or more on a small machine) ends with "interrupted" and status 130, not a traceback. ``links``,
which only talks to a running swarm and must answer at once, runs without cli.py and its models
(gridswarm/app/links.py)."""

import os
import sys


def main() -> int:
    argv = sys.argv[1:]
    try:
        if argv[:1] == ["links"]:
            from gridswarm.app.links import main as verb

            argv = argv[1:]
        else:
            from gridswarm.app.cli import main as verb
    except KeyboardInterrupt:
        print("gridswarm: interrupted", file=sys.stderr, flush=True)
        os._exit(130)  # nothing is written yet; the half-imported modules' clean-up could be interrupted again
    return verb(argv)


if __name__ == "__main__":
    sys.exit(main())
