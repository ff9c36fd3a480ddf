"""`python -m gateway.cli`: the `rodfeed` command line without its installed script."""

from gateway.cli.main import main

if __name__ == "__main__":
    main()
