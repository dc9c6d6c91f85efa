"""Language grounding: command parsing, a CLIP model of our own (``clip``), and object scores from dense
CLIP features pooled over the pixels whose rays hit each estimated object."""
