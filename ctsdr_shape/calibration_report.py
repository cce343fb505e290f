"""The calibration fit for people: the report `ctsdr calibrate` prints and its figure.

Both read a `calibration_fit.CalibrationFit` and change nothing; matplotlib is imported
only when a figure is drawn.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ctsdr_shape.calibration_fit import CalibrationFit
from ctsdr_shape.calibration_jig import Direction


def format_report(result: CalibrationFit) -> str:
    """The human-readable report `ctsdr calibrate` prints."""
    lines = [f'jig data: {result.source} (sha256 {result.source_sha256[:12]}...), '
             f'{result.n_samples} measurements',
             'model: rho[mm] = a * |strain[ue]|^b, nonlinear least squares of strain on the '
             'jig radius']
    for f in result.directions:
        pct = f'{f.confidence * 100:g}% CI'
        st = f.statistics
        lines += [
            '',
            f'{f.direction.value} ({st.n_samples} samples fitted, {f.dof} dof):',
            f'  a = {f.a_mm.value:<10.6g} mm  {pct} [{f.a_mm.ci_low:.6g}, {f.a_mm.ci_high:.6g}]',
            f'  b = {f.b.value:<10.5f}     {pct} [{f.b.ci_low:.5f}, {f.b.ci_high:.5f}]',
            f'  R^2 = {st.r_squared:.5f}   RMSE = {st.rmse_mm:.3f} mm (radius read from each '
            f'strain)   strain RMSE = {f.strain_rmse_ue:.1f} ue']
        if f.straight is not None:
            s = f.straight
            lines.append(f'  straight slot: mean {s.mean_strain_ue:+.1f} ue (sd '
                         f'{s.strain_sd_ue:.1f}, n={s.n_samples}), read as '
                         f'R{s.implied_radius_mm:.0f} mm')
        lines.append('  radius_mm  n  mean_ue     sd_ue   fit_ue     err_ue   radius_err_mm  '
                     'status')
        for r in f.residuals:
            status = 'EXCLUDED (bad fit)' if r.excluded else 'ok'
            lines.append(f'  {r.radius_mm:>9g} {r.n_samples:>2d} {r.mean_strain_ue:>+9.1f} '
                         f'{r.strain_sd_ue:>7.1f} {r.predicted_strain_ue:>+9.1f} '
                         f'{r.strain_error_ue:>+8.1f}   {r.radius_error_mm:>+10.2f}     '
                         f'{status}')
    warnings_ = result.warnings
    lines += ['', f'warnings ({len(warnings_)}):' if warnings_ else 'warnings: none']
    lines += [f'  - {w}' for w in warnings_]
    return '\n'.join(lines)


def plot_calibration_fit(result: CalibrationFit, path: str | Path) -> None:
    """PNG like the paper's calibration figure: radius vs strain, data and fit per direction."""
    # matplotlib is heavy and only needed here; the object API with the Agg canvas
    # leaves pyplot's global backend alone.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.5, 5.5), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    colours = {Direction.POSITIVE: 'tab:blue', Direction.NEGATIVE: 'tab:orange'}
    for f in result.directions:
        colour = colours[f.direction]
        rows = [r for r in f.residuals if not r.excluded]
        ax.errorbar([r.mean_strain_ue for r in rows], [r.radius_mm for r in rows],
                    xerr=[[r.mean_strain_ue - r.min_strain_ue for r in rows],
                          [r.max_strain_ue - r.mean_strain_ue for r in rows]],
                    fmt='o', ms=4, color=colour, capsize=3,
                    label=f'{f.direction.value} data (mean, trial range)')
        bad = [r for r in f.residuals if r.excluded]
        if bad:
            ax.plot([r.mean_strain_ue for r in bad], [r.radius_mm for r in bad], 'x',
                    color='tab:red', ms=8, mew=2, label=f'{f.direction.value} excluded (bad fit)')
        magnitudes = np.abs([r.mean_strain_ue for r in f.residuals])
        eps = np.linspace(magnitudes.min() * 0.9, magnitudes.max() * 1.1, 200)
        ax.plot(f.direction.sign * eps, f.model.a_mm * eps ** f.model.b, '-', color=colour,
                label=(f'{f.direction.value} fit: '
                       f'$\\rho = {f.model.a_mm:.0f}\\,|\\varepsilon|^{{{f.model.b:.3f}}}$, '
                       f'$R^2 = {f.statistics.r_squared:.4f}$'))
    ax.set_xlabel('strain [$\\mu\\varepsilon$]')
    ax.set_ylabel('radius of curvature [mm]')
    ax.set_title(f'Strain-curvature calibration ({result.source})')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc='upper center', bbox_to_anchor=(0.5, -0.14), ncol=2)
    fig.tight_layout()
    fig.savefig(str(path), format='png')
