"""`python -m pepnet` is the `pepnet` command."""

from pepnet.cli import app

if __name__ == "__main__":  # not when a spawned or forkserver process imports this as __mp_main__
    app(prog_name="pepnet")
