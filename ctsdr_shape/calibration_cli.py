"""`ctsdr calibrate JIG.csv -o calibration.yaml`: fit the calibration from jig data.

Prints the report (a, b with confidence intervals, R^2, residuals per radius and
direction, warnings), writes the calibration YAML and a PNG of the fit. User errors
(bad CSV, unwritable output, a fit that cannot be made) end with a one-line message
and exit status 1, never a traceback. The CSV layout is in `ctsdr_shape.calibration_jig`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctsdr_shape.calibration import save_calibration
from ctsdr_shape.calibration_fit import (DEFAULT_OUTLIER_SIGMA, DEFAULT_OUTLIER_THRESHOLD_MM,
                                         fit_calibration)
from ctsdr_shape.calibration_jig import read_jig_csv
from ctsdr_shape.calibration_report import format_report, plot_calibration_fit
from ctsdr_shape.errors import ShapeError

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_STRICT_WARNINGS = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('jig_csv', type=Path, metavar='JIG.csv',
                        help='jig measurements: columns radius_mm (empty or inf = straight '
                             'slot), direction (positive/negative), trial, strain_ue')
    parser.add_argument('-o', '--output', type=Path, required=True, metavar='CALIBRATION.yaml',
                        help='calibration file to write')
    parser.add_argument('--png', type=Path, default=None, metavar='PATH',
                        help='figure of the fit (default: the output path with .png)')
    parser.add_argument('--outlier-threshold-mm', type=float,
                        default=DEFAULT_OUTLIER_THRESHOLD_MM, metavar='X',
                        help='a radius is a bad fit when the fit of the other radii reads it '
                             'more than X mm off (and beyond --outlier-sigma); default '
                             '%(default)s')
    parser.add_argument('--outlier-sigma', type=float, default=DEFAULT_OUTLIER_SIGMA,
                        metavar='K', help='... and more than K standard errors off; default '
                                          '%(default)s')
    parser.add_argument('--strict', action='store_true',
                        help='treat warnings (excluded data, large straight-slot offset) as '
                             f'errors: write nothing and exit {EXIT_STRICT_WARNINGS}')


def run(args: argparse.Namespace) -> int:
    png = args.png if args.png is not None else args.output.with_suffix('.png')
    try:
        jig = read_jig_csv(args.jig_csv)
        result = fit_calibration(jig, outlier_threshold_mm=args.outlier_threshold_mm,
                                 outlier_sigma=args.outlier_sigma)
    except ShapeError as exc:
        print(f'ctsdr calibrate: {exc}', file=sys.stderr)
        return EXIT_ERROR
    print(format_report(result))
    if args.strict and result.warnings:
        print(f'ctsdr calibrate: {len(result.warnings)} warning(s) and --strict: nothing '
              'written', file=sys.stderr)
        return EXIT_STRICT_WARNINGS
    try:
        save_calibration(result.calibration, args.output)
        plot_calibration_fit(result, png)
    except OSError as exc:
        print(f'ctsdr calibrate: cannot write {exc.filename or ""}: {exc.strerror or exc}',
              file=sys.stderr)
        return EXIT_ERROR
    print(f'\nwrote {args.output} and {png}')
    return EXIT_OK
