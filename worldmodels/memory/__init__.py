"""The Model (thesis 3.1.3, 3.2.3): the mixture density head (`mdn`), the MDN-RNN with an LSTM or a
DNC (`mdnrnn`) and the Numba sampler of its mixtures (`sampler`, Algorithm 2)."""
