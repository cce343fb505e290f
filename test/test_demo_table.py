"""The demo's comparison prints the paper's own figures, labelled with their conditions."""
from __future__ import annotations

import numpy as np

from ctsdr_tools.demo import PAPER_TABLE, StepResult, TubeResult, print_table


def test_the_table_prints_the_papers_percentages_as_printed(capsys):
    steps = [StepResult(d_mm, 30, 1.0, 0.5, np.zeros(2), np.zeros((2, 2))) for d_mm in (10.0, 50.0)]
    results = [TubeResult(row.label, steps) for row in PAPER_TABLE]
    print_table(results)
    # the paper's row stands beside the full-insertion step (the last line of each tube)
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()
             if line[:1] == 'R' and line.split()[1] == '50.00'}
    # 0.97 / 45 mm is 2.16 %; the paper prints 2.14 %, and so must we
    assert '0.97 [ 2.14 %]' in lines['R117'] and '0.59 [ 1.31 %]' in lines['R117']
    assert '1.32 [ 2.92 %]' in lines['R39'] and '0.41 [ 0.92 %]' in lines['R39']
    assert lines['R117'].endswith('free bending')
    assert lines['R-inf'].endswith('drilled in Sawbones')
    assert '0.20 [ 0.44 %]' in lines['R-inf']
