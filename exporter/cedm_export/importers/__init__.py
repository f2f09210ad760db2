"""Importers: Decision Transformers trained by other tools become cedm policy files that run on
the DT forward every other DT runs on (docs/format.md, "Imported policies").

- `hf`: a Hugging Face `DecisionTransformerModel` `save_pretrained` folder (`import-hf`).
- `corl`: CORL's `algorithms/offline/dt.py` checkpoint and its `config.yaml` (`import-corl`).

Each translates its source's names and layouts to the DT layout of the policy file in one
declared table, reads every size it can from the source, and refuses a contradiction by naming
the field; `policy` writes the file, with the normalisation, return scale, target and action
scale the source used, and where they came from, in the provenance `cedm inspect` shows.
"""
