"""Settings of the tiny models the tests build: seconds to train, same code paths as the defaults."""

TINY = dict(
    learning_starts=60,
    batch_size=32,
    meta_batch_size=4,
    max_context=8,
    initial_embedding_steps=5,
    policy_kwargs=dict(net_arch=[32, 32], encoder_arch=dict(f=[32], g=[32]), decoder_arch=[32], representation_dim=8),
)
PEARL_TINY = dict(
    learning_starts=60,
    batch_size=32,
    meta_batch_size=4,
    context_size=8,
    context_buffer_size=50,
    policy_kwargs=dict(net_arch=[32, 32], encoder_arch=[32], latent_dim=3),
)
