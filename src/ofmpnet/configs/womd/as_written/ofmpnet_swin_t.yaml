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
    # "We keep the Swin-Transformer settings as described in [Swin]" (ofmpnet.tex:224), with heads
    # i = [3, 6, 12] (ofmpnet.tex:231): Swin-T's first three stages, depths 2-2-6; the code config: 2-2-2,
    # as the code (tools/train.py:133). Swin-T's window 7 does not tile the 128x128 tokens of the 512x512
    # input, so the window stays the code's 8 (a reconstruction).
    depths: [2, 2, 6]
