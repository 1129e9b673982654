# The task of the small preset's models (`--preset small`, `small/*`): the challenge's, on a 128x128 grid of
# the same 3.2 px/m (40 m x 40 m) with the SDC at column 64, row 96. For `submit --check` of an archive that
# `predict --allow-any-task` wrote with a small model, and for `grids`, `metrics` and `evaluate` at that size.
task:
  num_past_steps: 10
  num_future_steps: 80
  num_waypoints: 8
  cumulative_waypoints: false
  normalize_sdc_yaw: true
  grid_height_cells: 128
  grid_width_cells: 128
  sdc_y_in_grid: 96
  sdc_x_in_grid: 64
  pixels_per_meter: 3.2
  agent_points_per_side_length: 48
  agent_points_per_side_width: 16
