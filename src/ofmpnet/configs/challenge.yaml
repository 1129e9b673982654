# The Waymo Occupancy and Flow Challenge task (Waymo's OccupancyFlowTaskConfig defaults).
task:
  num_past_steps: 10
  num_future_steps: 80
  num_waypoints: 8
  cumulative_waypoints: false
  normalize_sdc_yaw: true
  grid_height_cells: 256
  grid_width_cells: 256
  sdc_y_in_grid: 192
  sdc_x_in_grid: 128
  pixels_per_meter: 3.2
  agent_points_per_side_length: 48
  agent_points_per_side_width: 16
