from common.procmain import main


def run():
    return main("slave")


if __name__ == "__main__":
    raise SystemExit(run())
