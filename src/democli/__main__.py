"""``python -m democli``: the same as the democli command."""

from democli.cli.app import main

if __name__ == "__main__":
    main()
