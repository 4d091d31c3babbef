"""`sddt pipeline`: data -> teacher -> distil -> quantize -> DDIM-15 export -> validate -> gate."""
