from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Waypoint(_message.Message):
    __slots__ = ("observed_vehicles_occupancy", "occluded_vehicles_occupancy", "all_vehicles_flow")
    OBSERVED_VEHICLES_OCCUPANCY_FIELD_NUMBER: _ClassVar[int]
    OCCLUDED_VEHICLES_OCCUPANCY_FIELD_NUMBER: _ClassVar[int]
    ALL_VEHICLES_FLOW_FIELD_NUMBER: _ClassVar[int]
    observed_vehicles_occupancy: bytes
    occluded_vehicles_occupancy: bytes
    all_vehicles_flow: bytes
    def __init__(self, observed_vehicles_occupancy: _Optional[bytes] = ..., occluded_vehicles_occupancy: _Optional[bytes] = ..., all_vehicles_flow: _Optional[bytes] = ...) -> None: ...

class ScenarioPrediction(_message.Message):
    __slots__ = ("scenario_id", "waypoints")
    SCENARIO_ID_FIELD_NUMBER: _ClassVar[int]
    WAYPOINTS_FIELD_NUMBER: _ClassVar[int]
    scenario_id: str
    waypoints: _containers.RepeatedCompositeFieldContainer[Waypoint]
    def __init__(self, scenario_id: _Optional[str] = ..., waypoints: _Optional[_Iterable[_Union[Waypoint, _Mapping]]] = ...) -> None: ...

class ChallengeSubmission(_message.Message):
    __slots__ = ("account_name", "unique_method_name", "authors", "affiliation", "description", "method_link", "scenario_predictions", "uses_lidar_data", "uses_camera_data", "uses_public_model_pretraining", "public_model_names", "num_model_parameters")
    ACCOUNT_NAME_FIELD_NUMBER: _ClassVar[int]
    UNIQUE_METHOD_NAME_FIELD_NUMBER: _ClassVar[int]
    AUTHORS_FIELD_NUMBER: _ClassVar[int]
    AFFILIATION_FIELD_NUMBER: _ClassVar[int]
    DESCRIPTION_FIELD_NUMBER: _ClassVar[int]
    METHOD_LINK_FIELD_NUMBER: _ClassVar[int]
    SCENARIO_PREDICTIONS_FIELD_NUMBER: _ClassVar[int]
    USES_LIDAR_DATA_FIELD_NUMBER: _ClassVar[int]
    USES_CAMERA_DATA_FIELD_NUMBER: _ClassVar[int]
    USES_PUBLIC_MODEL_PRETRAINING_FIELD_NUMBER: _ClassVar[int]
    PUBLIC_MODEL_NAMES_FIELD_NUMBER: _ClassVar[int]
    NUM_MODEL_PARAMETERS_FIELD_NUMBER: _ClassVar[int]
    account_name: str
    unique_method_name: str
    authors: _containers.RepeatedScalarFieldContainer[str]
    affiliation: str
    description: str
    method_link: str
    scenario_predictions: _containers.RepeatedCompositeFieldContainer[ScenarioPrediction]
    uses_lidar_data: bool
    uses_camera_data: bool
    uses_public_model_pretraining: bool
    public_model_names: _containers.RepeatedScalarFieldContainer[str]
    num_model_parameters: str
    def __init__(self, account_name: _Optional[str] = ..., unique_method_name: _Optional[str] = ..., authors: _Optional[_Iterable[str]] = ..., affiliation: _Optional[str] = ..., description: _Optional[str] = ..., method_link: _Optional[str] = ..., scenario_predictions: _Optional[_Iterable[_Union[ScenarioPrediction, _Mapping]]] = ..., uses_lidar_data: bool = ..., uses_camera_data: bool = ..., uses_public_model_pretraining: bool = ..., public_model_names: _Optional[_Iterable[str]] = ..., num_model_parameters: _Optional[str] = ...) -> None: ...
