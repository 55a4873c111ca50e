"""Networks (plain ``nn.Module``s, no Lightning): the LTX VAE and Video DiT, the T5 prompt encoder."""
