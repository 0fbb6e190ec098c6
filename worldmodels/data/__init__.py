"""The data: random rollouts on disk and the random policy that plays them (thesis 3.1.1,
Algorithm 1), and what the Vision and the Model train on (thesis 3.3.1): streamed frames, the
Model's episodes and Pommerman's raw state frames (thesis 4.3.1.3)."""
