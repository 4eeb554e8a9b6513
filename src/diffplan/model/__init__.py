"""Learned components: scene encoder, planning/prediction decoders, semantics, optimizer."""
