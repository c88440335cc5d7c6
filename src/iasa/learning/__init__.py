"""Double DQN for pilots and copilots, trained as populations in one batched computation."""
