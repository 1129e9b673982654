"""The model zoo: one registry, one input/output contract (`ofmpnet.features`).

    from ofmpnet import models
    model = models.create("ofmpnet_swin_t")                 # paper size, 256x256 challenge grid
    model = models.create("ofmpnet_swin_t", preset="small") # 128x128, narrow, trains on a 2-core CPU
    out = model(model.example_inputs(2))                     # [B, K, 4, H, W]

Every model is an `nn.Module` taking `ModelInputs` and returning [B, K, 4, H, W]: logits of observed and
occluded occupancy and backward flow (dx, dy) in grid cells (`model_inputs.OUTPUT_CHANNELS`). It has a
`feature_config` (the input sizes it was built for), `example_inputs(batch_size)` and `output_classes`:
the vehicles by default; a learned model built with `output_classes=["vehicles", "pedestrians", "cyclists"]`
returns [B, K, 12, H, W], each class's four channels in turn (`model_inputs.vehicle_output` takes the first four).
"""

from ofmpnet.models.registry import create, list_models, register_model

__all__ = ["create", "list_models", "register_model"]
