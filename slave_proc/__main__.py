from common.procmain import main

from .node import SlaveNode


def run(argv=None):
    return main(SlaveNode, argv)


if __name__ == "__main__":
    raise SystemExit(run())
