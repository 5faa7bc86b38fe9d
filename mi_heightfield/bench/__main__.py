"""``python -m mi_heightfield.bench scenes [--spp N] [--only NAME ...]``."""

import argparse

import mi_heightfield  # noqa: F401  (variant, LLVM check, plugins)

from . import scenes


def main():
    parser = argparse.ArgumentParser(prog='python -m mi_heightfield.bench', description=__doc__)
    commands = parser.add_subparsers(dest='command', required=True)
    render = commands.add_parser('scenes', help='render the example scenes into figures/')
    render.add_argument('--spp', type=int, default=64)
    render.add_argument('--only', nargs='*', default=None, help='scene names (file stems)')
    args = parser.parse_args()
    if args.command == 'scenes':
        scenes.main(args.spp, args.only)


if __name__ == '__main__':
    main()
