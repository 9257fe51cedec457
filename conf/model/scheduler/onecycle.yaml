_target_: insconv.lit.schedules.one_cycle
interval: step
pct_start: 0.3
div_factor: 25.0
final_div_factor: 10000.0
