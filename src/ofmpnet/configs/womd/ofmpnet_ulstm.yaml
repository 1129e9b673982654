# Paper row "ULSTM": U-Net 64-128-256-512 with ConvLSTMs over the history at 1/2 and 1/8 scale (OFPNet
# core/models/unet_lstm.py, which has no dropout), one joint head. Trained with the OFMPNet recipe of
# ../womd.yaml; OFPNet's own (AdamW 5e-4, cosine, 5 epochs, batch 8, its loss) is in docs/fidelity.md.
extends: ../womd.yaml
name: womd_ofmpnet_ulstm
model:
  name: ofmpnet_ulstm
