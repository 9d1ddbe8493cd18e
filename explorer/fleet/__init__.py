"""Several Explorers on one mission (issue 23): a common frame (`align`) and deposits seen by two
merged once (`merge`). Pure: numpy arrays and schema messages in and out, no I/O."""
