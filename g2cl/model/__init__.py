"""The model: backbones, the Siamese encoder, its card, images as it sees them, embedding,
checkpoint files and devices."""
