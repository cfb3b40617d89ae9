"""Click sub-commands of the ``latentshield`` CLI, one module per stage, each with a
``COMMANDS`` tuple that `latentshield.cli` registers; `commands.common` holds what they share."""
