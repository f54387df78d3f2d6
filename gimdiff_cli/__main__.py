"""`python -m gimdiff_cli` runs the same command line as the `gimdiff` script."""

from gimdiff_cli.cli import main

if __name__ == "__main__":
    main()
