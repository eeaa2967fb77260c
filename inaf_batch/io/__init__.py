"""Output file formats, written without the libraries that read them."""
