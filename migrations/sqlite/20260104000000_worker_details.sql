-- What a worker says about its machine when it registers (all optional: older workers send none).
ALTER TABLE workers ADD COLUMN host TEXT;
ALTER TABLE workers ADD COLUMN cores INTEGER;
ALTER TABLE workers ADD COLUMN memory_mib INTEGER;
ALTER TABLE workers ADD COLUMN version TEXT;
