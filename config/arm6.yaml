# Two-link, six-muscle planar arm (Katayama & Kawato 1993) as in Section 4 of the SOOC paper.
# Values and sign conventions: shared/reference/arm_model.md. SI units.
segments:
  I1: 0.0477     # kg m^2
  I2: 0.0588     # kg m^2
  M1: 1.59       # kg (does not enter eq. 30-31)
  M2: 1.44       # kg
  L1: 0.30       # m
  L2: 0.35       # m (0.30 in one re-implementation; 0.35 is cited to p. 356 of the original)
  Lg1: 0.18      # m
  Lg2: 0.21      # m
joints: [shoulder, elbow]
muscles:
  names: [shoulder_flexor, shoulder_extensor, elbow_flexor, elbow_extensor,
          biarticular_flexor, biarticular_extensor]
  # moment-arm matrix A (2 x 6), rows shoulder and elbow, m
  moment_arms:
    - [0.040, -0.040, 0.0, 0.0, 0.028, -0.028]
    - [0.0, 0.0, 0.025, -0.025, 0.035, -0.035]
  r: [-0.03491, -0.03491, -0.02182, -0.02182, -0.05498, -0.05498]          # m
  lm_minus_l0: [0.09076, 0.02793, 0.05672, -0.00436, 0.14294, 0.01343]     # m
  k0: 810.8    # N/m
  k: 1621.6    # N/m
  b0: 54.1     # N s/m
  b: 108.1     # N s/m
noise:
  level: acceleration    # acceleration (eq. 36), torque (G = [0; M(q)^-1 diag(sigma)]) or activation
  sigma: [0.5, 0.5]      # (signal-dependent: G = [0; -M(q)^-1 A diag(activation_sigma u)], one channel per muscle)
  activation_sigma: 0.0  # N/sqrt(Hz) of tension noise per unit activation (level activation)
