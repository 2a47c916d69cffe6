"""ResAD model: Transfuser encoder (`encoder`, `resnet`), diffusion decoder, ranker and the
pure entry points in `resad` (init / encode / denoise / sample / rank / plan).

Submodules are imported explicitly (`from resad_jax.model import encoder`), so importing the
package stays cheap.
"""
