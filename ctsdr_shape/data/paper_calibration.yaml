# ctsdr strain -> curvature calibration.
# power_law: rho[mm] = a * |strain[microstrain]|^b; linear_beam: kappa[1/m] = strain * 1e-6 / core_offset_m.
# positive strain -> positive curvature (toward +y of the shape frame).
ctsdr_calibration: 1
units:
  strain: microstrain
  radius: mm
  core_offset: m
  curvature: 1/m
positive:
  model: power_law
  a: 284000.0
  b: -1.08
negative:
  model: power_law
  a: 150000.0
  b: -0.999
provenance:
  date: '2025'
  source: 'OFDR CT-SDR paper, Step III, Eqs. (1)-(2): jig slots straight and R35-R100 mm in 5 mm steps, both directions, three trials each; ODiSI 6000 at 31.25 Hz, 0.65 mm pitch'
  source_sha256: ''
  notes: 'Published fit; the raw jig data are not shipped, so no fit statistics.'
