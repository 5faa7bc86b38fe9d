"""``python -m mi_heightfield.bench scenes | scaling``: write figures and tables into figures/."""

import argparse

import mi_heightfield  # noqa: F401  (variant, LLVM check, plugins)

from . import scaling, scenes


def main():
    parser = argparse.ArgumentParser(prog='python -m mi_heightfield.bench', description=__doc__)
    commands = parser.add_subparsers(dest='command', required=True)
    render = commands.add_parser('scenes', help='render the example scenes into figures/')
    render.add_argument('--spp', type=int, default=64)
    render.add_argument('--only', nargs='*', default=None, help='scene names (file stems)')
    scale = commands.add_parser('scaling', help='MMM vs the Embree mesh over field sizes')
    scale.add_argument('--quick', action='store_true', help='N = 256, 512, 1024 only')
    scale.add_argument('--rays', type=int, default=1024, help='camera rays per side')
    args = parser.parse_args()
    if args.command == 'scenes':
        scenes.main(args.spp, args.only)
    else:
        sizes = (256, 512, 1024) if args.quick else (256, 512, 1024, 2048, 4096)
        scaling.main(sizes, args.rays)


if __name__ == '__main__':
    main()
