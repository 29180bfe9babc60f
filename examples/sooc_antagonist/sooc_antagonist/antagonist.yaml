# A reach of the example plug-in model (installed: pip install examples/sooc_antagonist).
model: antagonist          # its entry point; or sooc_antagonist:MODEL
task:
  T: 0.5
  N: 100
  target: 0.5              # rad
  q_var: 1.0e+3
  c: 0.05
propagation: linear        # exact for this model: the drift is affine in x, the noise independent of x
montecarlo: {samples: 2000, dt: 1.0e-4}   # the joint is stiff: Euler-Maruyama needs dt <= 1e-4 s (mean bias 0.5 mrad; 6.6 mrad at 5e-4 s)
