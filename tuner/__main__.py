import sys

from tuner.cli import main

if __name__ == "__main__":   # not in a worker process that imports this module again (spawn)
    sys.exit(main())
