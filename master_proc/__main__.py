from common.procmain import main

from .node import MasterNode


def run(argv=None):
    return main(MasterNode, argv)


if __name__ == "__main__":
    raise SystemExit(run())
