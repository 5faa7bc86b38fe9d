"""``python -m mi_heightfield.bench NAME [--quick]``: NAME is scenes, scaling, secondary,
profile, pareto, frames, depths, tiles, distributed, media, gradients or all.

Every benchmark writes its tables (``*.md``) and plots or images (``*.png``) into
``figures/``; ``all`` runs them one after the other. ``--quick`` runs each on smaller
fields with fewer rays and samples (a few minutes in all) and writes into
``figures/quick/``, to check the harness without touching the published figures.
"""

import argparse
import importlib
import time

import mi_heightfield  # noqa: F401  (variant, LLVM check, plugins)

from . import FIGURES, check_repository

BENCHMARKS = ('scenes', 'scaling', 'secondary', 'profile', 'pareto', 'frames', 'depths',
              'tiles', 'distributed', 'media', 'gradients')


def run(name, quick):
    """Run the benchmark ``name``, its module imported here: ``distributed`` needs Dask (the
    extra of that name), which the others do not."""
    benchmark = importlib.import_module(f'{__package__}.{name}')
    output = FIGURES / 'quick' if quick else FIGURES
    output.mkdir(parents=True, exist_ok=True)
    if name == 'scenes':
        benchmark.main(spp=8 if quick else 64, output=output)
    elif name in ('scaling', 'secondary'):
        benchmark.main(benchmark.QUICK_SIZES if quick else benchmark.SIZES,
                       rays=256 if quick else 1024, repeats=3 if quick else 5, output=output)
    elif name == 'profile':
        benchmark.main(benchmark.QUICK_SIZES if quick else benchmark.SIZES,
                       rays=256 if quick else 1024, output=output)
    elif name == 'pareto':
        benchmark.main(quick=quick, repeats=3 if quick else 5, output=output)
    elif name == 'media':
        benchmark.main(spp=4 if quick else 32, output=output)
    else:  # frames, depths, tiles, distributed, gradients
        benchmark.main(quick=quick, output=output)


def main():
    parser = argparse.ArgumentParser(prog='python -m mi_heightfield.bench', description=__doc__)
    parser.add_argument('benchmark', choices=BENCHMARKS + ('all',))
    parser.add_argument('--quick', action='store_true',
                        help='small fields, few rays and samples: checks the harness')
    args = parser.parse_args()
    check_repository()
    for name in BENCHMARKS if args.benchmark == 'all' else (args.benchmark,):
        start = time.perf_counter()
        run(name, args.quick)
        print(f"[{name}: {time.perf_counter() - start:.0f} s]", flush=True)


if __name__ == '__main__':
    main()
