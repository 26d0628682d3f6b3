"""`python -m relayjax.train`: the command line (relayjax.train.cli)."""

from relayjax.train.cli import main

if __name__ == "__main__":
    main()
