# The drunken spider (Section 3.1): the cost of each target against the noise g, and where the
# optimal choice switches from the bridge (right) to the detour (left).
task: spider.yaml
grid:
  g: {range: [0.0, 1.0, 0.05]}   # 21 points
montecarlo: {samples: 200, seed: 0}
