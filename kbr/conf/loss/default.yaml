ssim_weight: 0.85      # photometric = 0.85 (1 - SSIM) / 2 + 0.15 L1
smooth_weight: 0.001   # edge-aware smoothness, scaled by 1 / 2^s per scale
use_min: true          # minimum reconstruction over the supports
automask: true         # Monodepth2 automasking
# true: a support's sample that lands outside it (border-clamped by grid_sample) is left out of the
# minimum; official: false (it competes, and wins on the textureless sky at the top edge)
mask_out_of_view: false
