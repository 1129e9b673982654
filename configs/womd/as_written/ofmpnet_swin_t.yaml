# Paper row "Swin-T", trained as the paper writes (../../womd_as_written.yaml). The code
# recipe's is ../ofmpnet_swin_t.yaml, with the same model (tests/test_train.py checks).
extends: ../../womd_as_written.yaml
name: womd_as_written_ofmpnet_swin_t
model:
  name: ofmpnet_swin_t
  overrides:
    # the history flow F_h as two channels (x, y) (ofmpnet.tex:176, 185); the code config:
    # dxdy_speed, ours (dx, dy and log(1 + speed))
    history_flow_features: dxdy
