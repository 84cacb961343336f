from common.procmain import main

from .node import PlantNode


def run(argv=None):
    return main(PlantNode, argv)


if __name__ == "__main__":
    raise SystemExit(run())
