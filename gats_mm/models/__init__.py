"""The models built on the core: the language model's head and loss, the text tokenizer, the
readers of text (our LM or MiniLM, HuggingFace wrappers), the ViT of section 5.2, the bimodal
model of section 5.1, the VQ image tokenizer and the named model sizes."""
