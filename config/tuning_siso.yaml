# hosm-tune: implicit, model, epsilon 30 ms, alpha 520 m/s^3, implicit_horizon 0.02 s, model_cutoff 75 Hz
# hosm-tune --alpha 520 --alpha1 300 --laws implicit --sources model --epsilons 0.03 --gain-factors 0.75,1,1.25 --refine 16 --hold epsilon
# joint search siso+mimo: cost 0.956
# cost (the larger of each mode's cost over its paper's bench figure (siso 1.38 mm, mimo 1.84 mm); siso's cost: worst max error with median chattering <= 2 V, no run diverged, the hardest corners within 2.76 mm, and on the paper's model (16 seeds) mean max error <= 0.161 mm and mean chattering <= 2.01 V (the paper's law's 8.06 V / 4); mimo's cost: worst max error with median chattering <= 1.3 V, no run diverged, the hardest corners within 3.68 mm, and on the paper's model (16 seeds) mean max error <= 0.220 mm and mean chattering <= 1.27 V (the paper's law's 5.06 V / 4)):
# siso: 1.319 mm over 232 runs, plant bench, valve 50-150 Hz, delay 0-2 periods, noise on
# paper model 0.148 mm, 0.95 V (8.5x)
controller:
  ros__parameters:
    mode: siso
    law: implicit
    implicit_horizon: 0.02
    pressure_horizon: 0.015
    acceleration_source: model
    acceleration_cutoff: 200.0
    levant_lipschitz: 200.0
    model_cutoff: 75.0
    alpha: 520.0
    gains_file: gains_default.csv
