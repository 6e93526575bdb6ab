"""The pure RL library users import into their own trainers: answer parsing, jitted rewards, the
one-to-one matching they use, and GRPO's advantages and loss (arrays in, arrays out; no trainer,
model loader or dataset)."""
