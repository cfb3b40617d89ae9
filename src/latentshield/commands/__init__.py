"""Click sub-commands of the ``latentshield`` CLI, grouped by stage; `latentshield.cli`
registers them."""
