"""`ctsdr demo`: the README's main job, a short simulated trial set through the trial runner.

A thin alias of `ctsdr trial` with demo defaults: the same code
(`ctsdr_tools.trial_ros.run_trial_set`: `bringup.Rig` with the sim profile, `TrialRunner`
on `RosTrialRig`, one bag per trial, then the evaluation table and the figures). It runs
the paper's free-bending protocol (config/protocols/free_bending.yaml) for the R117, R50
and R39 tubes and its Sawbones drilling protocol (sawbones_drilling.yaml, mock_odisi in
its drilling mode) for one tube, R39 (drilled R46), one repeat each, non-interactive,
faster than real time (`--time-scale`, default 6). Demo settings beside the protocols':

- mock_odisi `sensitivity` 1.0 (config/mock_odisi.yaml's 0.9 is the mock's guess, not a
  figure of the paper: with it the R50 and R39 tubes leave their plan by 3.5 and 4.4 mm
  at full insertion and the supervisor trips at its 2 mm margin, as it should). With 1.0
  (the 10 mm strain ramp, noise and null gauges remain) the simulated errors at 50 mm are
  of the paper's order: R117 0.52, R50 1.18, R39 1.48 mm against its 0.97, 0.78, 1.32;
- the rig's own supervisor and drive settings (100 ms shape timeout, 3 refused frames,
  3 tip-error frames over the 2 mm margin, 250 ms device watchdog).
All can be set back with `--set`.
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

DEMO_SETTINGS = ('mock_odisi.sensitivity=1.0',)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--tubes', default='R117,R50,R39',
                        help="free-bending tubes, comma-separated ('' = none)")
    parser.add_argument('--drill-tubes', default='R39',
                        help="tubes drilled in Sawbones, comma-separated ('' = none; the "
                        'protocol has R-inf, R117, R50, R39)')
    parser.add_argument('--repeats', type=int, default=1, help='repeats per tube (paper: 3)')
    parser.add_argument('--travel-mm', type=float, default=None,
                        help="stage travel, mm (default: the protocols' 50 mm)")
    parser.add_argument('--time-scale', type=float, default=6.0,
                        help='speeds x K, durations / K (1 = real time; at most 6.67: '
                        '10 mm/s)')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='NODE.PARAM=VALUE', help='as for ctsdr bringup (after the '
                        "demo's: " + ', '.join(DEMO_SETTINGS) + ')')
    parser.add_argument('--firmware', action='store_true', help='the sketch under simavr')
    parser.add_argument('--out', type=Path, default=None,
                        help='bags, table, figures and logs (default out/demo-TIME)')


def run(args: argparse.Namespace) -> int:
    from ctsdr_tools.bringup import config_dir
    from ctsdr_tools.trial import TrialError, load_protocol
    from ctsdr_tools.trial_ros import TrialJob, run_trial_set

    if args.travel_mm is not None and not 1.0 <= args.travel_mm <= 50.0:
        print(f'ctsdr demo: --travel-mm {args.travel_mm:g}: expected 1 .. 50 (the stage)')
        return 2
    jobs = []
    try:
        for name, tubes in (('free_bending', args.tubes), ('sawbones_drilling', args.drill_tubes)):
            chosen = tuple(t.strip() for t in tubes.split(',') if t.strip())
            if not chosen:
                continue
            protocol = load_protocol(config_dir() / 'protocols' / f'{name}.yaml')
            if args.travel_mm is not None:
                protocol = dataclasses.replace(protocol, stage_travel_m=args.travel_mm * 1e-3)
            jobs.append(TrialJob(protocol, chosen, args.repeats))
    except TrialError as exc:
        print(f'ctsdr demo: {exc}')
        return 2
    if not jobs or args.repeats < 1:
        print('ctsdr demo: nothing to run (--tubes and --drill-tubes empty, or --repeats < 1)')
        return 2
    out = args.out or Path('out') / f'demo-{time.strftime("%Y%m%d-%H%M%S")}'
    what = ' + '.join(f'{job.protocol.name} ({", ".join(job.tubes)})' for job in jobs)
    print(f'[demo] {what}, {args.repeats} repeat(s), time scale {args.time_scale:g}; '
          f'output in {out}', flush=True)
    return run_trial_set(jobs, out=out, yes=True, time_scale=args.time_scale,
                         overrides=[*DEMO_SETTINGS, *args.overrides], firmware=args.firmware,
                         prog='ctsdr demo')
