# @package _global_
# KBR_SMOKE unset or 0: the configured budgets as they are.
