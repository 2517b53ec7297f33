-- Counters kept by the store itself, exact on both engines (see ../sqlite's migration of the
-- same name): `metric_points`, the points ever stored (GET /metrics).
CREATE TABLE counters (
    name   TEXT COLLATE "C" PRIMARY KEY,
    value  BIGINT NOT NULL
);
INSERT INTO counters (name, value) VALUES ('metric_points', 0);
