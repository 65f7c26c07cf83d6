"""What ``vmci serve`` computes, free of Zenoh and asyncio: one rig's stream state, the service
configuration, and the percentile statistics its metrics carry."""
