"""The pure RL library users import into their own trainers: answer parsing, jitted rewards and the
one-to-one matching they use (arrays in, arrays out; no trainer, model loader or dataset)."""
