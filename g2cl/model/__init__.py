"""The model: backbones, the Siamese encoder, its card, images as it sees them, embedding
(with its batch norms folded into the convolutions), checkpoint files and devices."""
