"""Vehicle client: MPPI with the function encoder, online adaptation, the Zenoh link and the server SDK."""
