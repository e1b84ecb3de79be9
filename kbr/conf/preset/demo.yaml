# @package _global_
# The CPU demo (the default of `python train.py`): small networks trained from scratch on the
# embedded procedural dataset, a few minutes on 2 cores.
defaults:
  - override /model: small
  - override /data: synthetic
  - override /trainer: cpu

# Three departures from the paper recipe, for this scale only (96x160 frames, ~400 steps from
# scratch; measured with benchmarks/learning.py, docs/demo.md):
# - the corrected pixel conventions: the official warp normalises by W - 1, a zoom of half a pixel
#   at the image borders, which here is as large as the motion of distant points and teaches the
#   network to bring the sky close;
# - no AR-Aug: its crops of 96x160 frames (upsampled, narrower views) stall learning at this
#   budget, with the dataset's K as much as with learned K. `+experiment=kbr` (or any experiment)
#   sets the method toggles explicitly, AR-Aug included;
# - out-of-view samples left out of the minimum reprojection: border-clamped samples read the
#   flat sky at the top edge for free whatever its depth, so the top rows came out near.
recipe: corrected
method:
  ar_aug: false
loss:
  mask_out_of_view: true
