"""The Vision (thesis 3.1.2, 4.3.1.2): the ConvVAE (`vae`), Pommerman's dense VAE and AE (`dense`),
and their files and encodings (`files`)."""
