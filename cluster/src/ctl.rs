//! `pnp ctl`: the control-API client.
