# @package _global_
# KBR_SMOKE unset or 0.
