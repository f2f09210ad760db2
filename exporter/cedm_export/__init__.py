"""cedm_export: the translate-time side of cedm.

PyTorch reference modules with the reference repositories' own state_dict names, the policy-file
writer (one .safetensors per deployment), golden-file generation for parity tests, and dataset
helpers. See docs/format.md for the file layout.
"""

FORMAT_VERSION = "1"
