ssim_weight: 0.85      # photometric = 0.85 (1 - SSIM) / 2 + 0.15 L1
smooth_weight: 0.001   # edge-aware smoothness, scaled by 1 / 2^s per scale
use_min: true          # minimum reconstruction over the supports
automask: true         # Monodepth2 automasking
