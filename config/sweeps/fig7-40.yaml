# A 40-point slice of fig7-1000.yaml (the same axes, fewer values): the sweep speed at small size.
# mamba-hil sweep config/sweeps/fig7-40.yaml --out sweeps/fig7-40 --workers 1   (then --workers 2)
base: ../scenarios/fig7.yaml
runner: dynamic
axes:
  guidance.r_m_margin: [1.0, 2.0]
  obstacles.0.center.1: [-0.5, 0.5]
  sim.current_m_s: [[0.0, 0.0], [0.02, 0.0]]
  seed: [0, 1, 2, 3, 4]
combine: product
