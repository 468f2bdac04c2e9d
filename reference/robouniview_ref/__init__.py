"""PyTorch / numpy reference of the RoboUniView vision stages after the ViT (docs/model.md §3-§5).

Modules mirror the authors' code (liufanfanlff/RoboUniview) so that ``state_dict()`` keys are
the authors' tensor names:

* ``camera``     CALVIN calibration helpers and the per-step reference points (float64 numpy).
* ``uvformer``   cosFormer self-attention, MSDeformAttn, the UVFormer decoder, DETR's sine
                 position embedding.
* ``petr``       the gripper camera's PETR position embedding.
* ``perceiver``  OpenFlamingo's PerceiverResampler (the upstream class when installed).
* ``fusion``     the container that holds them under the authors' attribute names
                 (``uvformer``, ``alignment_layer``, ``petr``, ``perceiver``).
"""
