# @package _global_
# KBR_SMOKE=1 with the small networks: they stay as they are.
