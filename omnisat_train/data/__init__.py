"""The data pipeline: embodiment specs, pretokenization into checksummed webdataset shards, and weighted,
resumable embodiment mixing. Depends on the episodes, the tokenizer and the core."""
