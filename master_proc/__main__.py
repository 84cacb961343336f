from common.procmain import main


def run():
    return main("master")


if __name__ == "__main__":
    raise SystemExit(run())
