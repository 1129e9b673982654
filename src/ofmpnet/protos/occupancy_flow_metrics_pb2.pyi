from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from typing import ClassVar as _ClassVar, Optional as _Optional

DESCRIPTOR: _descriptor.FileDescriptor

class OccupancyFlowTaskConfig(_message.Message):
    __slots__ = ("num_past_steps", "num_future_steps", "num_waypoints", "cumulative_waypoints", "normalize_sdc_yaw", "grid_height_cells", "grid_width_cells", "sdc_y_in_grid", "sdc_x_in_grid", "pixels_per_meter", "agent_points_per_side_length", "agent_points_per_side_width")
    NUM_PAST_STEPS_FIELD_NUMBER: _ClassVar[int]
    NUM_FUTURE_STEPS_FIELD_NUMBER: _ClassVar[int]
    NUM_WAYPOINTS_FIELD_NUMBER: _ClassVar[int]
    CUMULATIVE_WAYPOINTS_FIELD_NUMBER: _ClassVar[int]
    NORMALIZE_SDC_YAW_FIELD_NUMBER: _ClassVar[int]
    GRID_HEIGHT_CELLS_FIELD_NUMBER: _ClassVar[int]
    GRID_WIDTH_CELLS_FIELD_NUMBER: _ClassVar[int]
    SDC_Y_IN_GRID_FIELD_NUMBER: _ClassVar[int]
    SDC_X_IN_GRID_FIELD_NUMBER: _ClassVar[int]
    PIXELS_PER_METER_FIELD_NUMBER: _ClassVar[int]
    AGENT_POINTS_PER_SIDE_LENGTH_FIELD_NUMBER: _ClassVar[int]
    AGENT_POINTS_PER_SIDE_WIDTH_FIELD_NUMBER: _ClassVar[int]
    num_past_steps: int
    num_future_steps: int
    num_waypoints: int
    cumulative_waypoints: bool
    normalize_sdc_yaw: bool
    grid_height_cells: int
    grid_width_cells: int
    sdc_y_in_grid: int
    sdc_x_in_grid: int
    pixels_per_meter: float
    agent_points_per_side_length: int
    agent_points_per_side_width: int
    def __init__(self, num_past_steps: _Optional[int] = ..., num_future_steps: _Optional[int] = ..., num_waypoints: _Optional[int] = ..., cumulative_waypoints: bool = ..., normalize_sdc_yaw: bool = ..., grid_height_cells: _Optional[int] = ..., grid_width_cells: _Optional[int] = ..., sdc_y_in_grid: _Optional[int] = ..., sdc_x_in_grid: _Optional[int] = ..., pixels_per_meter: _Optional[float] = ..., agent_points_per_side_length: _Optional[int] = ..., agent_points_per_side_width: _Optional[int] = ...) -> None: ...

class OccupancyFlowMetrics(_message.Message):
    __slots__ = ("num_waypoints_with_observed_occupancy", "num_waypoints_with_occluded_occupancy", "num_waypoints_with_flow", "vehicles_observed_auc", "vehicles_observed_iou", "vehicles_occluded_auc", "vehicles_occluded_iou", "vehicles_flow_epe", "vehicles_flow_warped_occupancy_auc", "vehicles_flow_warped_occupancy_iou")
    NUM_WAYPOINTS_WITH_OBSERVED_OCCUPANCY_FIELD_NUMBER: _ClassVar[int]
    NUM_WAYPOINTS_WITH_OCCLUDED_OCCUPANCY_FIELD_NUMBER: _ClassVar[int]
    NUM_WAYPOINTS_WITH_FLOW_FIELD_NUMBER: _ClassVar[int]
    VEHICLES_OBSERVED_AUC_FIELD_NUMBER: _ClassVar[int]
    VEHICLES_OBSERVED_IOU_FIELD_NUMBER: _ClassVar[int]
    VEHICLES_OCCLUDED_AUC_FIELD_NUMBER: _ClassVar[int]
    VEHICLES_OCCLUDED_IOU_FIELD_NUMBER: _ClassVar[int]
    VEHICLES_FLOW_EPE_FIELD_NUMBER: _ClassVar[int]
    VEHICLES_FLOW_WARPED_OCCUPANCY_AUC_FIELD_NUMBER: _ClassVar[int]
    VEHICLES_FLOW_WARPED_OCCUPANCY_IOU_FIELD_NUMBER: _ClassVar[int]
    num_waypoints_with_observed_occupancy: int
    num_waypoints_with_occluded_occupancy: int
    num_waypoints_with_flow: int
    vehicles_observed_auc: float
    vehicles_observed_iou: float
    vehicles_occluded_auc: float
    vehicles_occluded_iou: float
    vehicles_flow_epe: float
    vehicles_flow_warped_occupancy_auc: float
    vehicles_flow_warped_occupancy_iou: float
    def __init__(self, num_waypoints_with_observed_occupancy: _Optional[int] = ..., num_waypoints_with_occluded_occupancy: _Optional[int] = ..., num_waypoints_with_flow: _Optional[int] = ..., vehicles_observed_auc: _Optional[float] = ..., vehicles_observed_iou: _Optional[float] = ..., vehicles_occluded_auc: _Optional[float] = ..., vehicles_occluded_iou: _Optional[float] = ..., vehicles_flow_epe: _Optional[float] = ..., vehicles_flow_warped_occupancy_auc: _Optional[float] = ..., vehicles_flow_warped_occupancy_iou: _Optional[float] = ...) -> None: ...
