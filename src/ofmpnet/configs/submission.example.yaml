# Submission metadata for `ofmpnet predict --metadata submission.example`: the fields of
# Waymo's ChallengeSubmission proto. Flags of the same name (--account-name, --authors, ...) override.
# Required: account_name, unique_method_name, authors, uses_lidar_data, uses_camera_data,
# uses_public_model_pretraining, and num_model_parameters (default: the model's count, e.g. "13M").
account_name: me@example.com        # the email registered at waymo.com/open
unique_method_name: OFMPNet-SwinT   # short; only a user's latest result of a method is listed
authors:
  - Author One
  - Author Two
affiliation: Example University
description: Swin-T encoder, FPN decoder and a flow-guided occupancy head on rasterised history and map.
method_link: https://example.com/ofmpnet
uses_lidar_data: false
uses_camera_data: false
uses_public_model_pretraining: false
public_model_names: []              # the open-source models used, if uses_public_model_pretraining
# num_model_parameters: 13M         # an integer and a suffix K, M, B or T
