"""Sub-commands of `cpf` that are not the agent runtime itself."""
