"""Text understanding: the sentence encoder, category nouns, captions (DESIGN section 9)."""
