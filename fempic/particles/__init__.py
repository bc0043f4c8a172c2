"""The parcels: their state (parcels), walls and exits (walls), moving between ranks
(migration), the silo's feed (feed), the outlet and the discharge ledger (outlet)."""
