# A per-stage Make pipeline: every stage is its own target, so changing one
# stage's options rebuilds only that stage and what depends on it.
#
#     make -C sample_models MODEL=wheel_rim.step
#     make -C sample_models MODEL=wheel_rim.step STRETCH_OPTS="--resolution 5.625"
#
# Options live in build/<stage>.opts files that are rewritten only when their
# text changes, so Make sees an option change as a changed prerequisite.

NMCOMPILE ?= ../.venv/bin/nmcompile
MODEL     ?= filleted_part.step
B         := build/$(basename $(MODEL))

# Extra options per stage, as `nmcompile stage NAME` takes them; empty means the
# defaults declared in the code (`nmcompile options` lists every one).
READ_OPTS      ?=
POLYLINE_OPTS  ?=
SEW_OPTS       ?=
SEAMGRAPH_OPTS ?=
STRETCH_OPTS   ?=
TEXFIT_OPTS    ?=
ATLAS_OPTS     ?=
PACK_OPTS      ?=

.PHONY: all clean FORCE
all: $(B).nmpack

# build/X.stage.opts holds the options of one stage; touched only on change
$(B).%.opts: FORCE
	@mkdir -p $(dir $@)
	@echo '$($(shell echo $* | tr a-z A-Z)_OPTS)' | cmp -s - $@ || echo '$($(shell echo $* | tr a-z A-Z)_OPTS)' > $@

$(B).read.h5: $(MODEL) $(B).read.opts
	$(NMCOMPILE) -q stage read $< -o $@ $(READ_OPTS)
$(B).polyline.h5: $(B).read.h5 $(B).polyline.opts
	$(NMCOMPILE) -q stage polyline $< -o $@ $(POLYLINE_OPTS)
$(B).sew.h5: $(B).polyline.h5 $(B).read.h5 $(B).sew.opts
	$(NMCOMPILE) -q stage sew $(B).polyline.h5 $(B).read.h5 -o $@ $(SEW_OPTS)
$(B).seamgraph.h5: $(B).sew.h5 $(B).read.h5 $(B).seamgraph.opts
	$(NMCOMPILE) -q stage seamgraph $(B).sew.h5 $(B).read.h5 -o $@ $(SEAMGRAPH_OPTS)
$(B).stretch.h5: $(B).read.h5 $(B).stretch.opts
	$(NMCOMPILE) -q stage stretch $< -o $@ $(STRETCH_OPTS)
$(B).texfit.h5: $(B).stretch.h5 $(B).texfit.opts
	$(NMCOMPILE) -q stage texfit $< -o $@ $(TEXFIT_OPTS)
$(B).atlas.h5: $(B).texfit.h5 $(B).atlas.opts
	$(NMCOMPILE) -q stage atlas $< -o $@ $(ATLAS_OPTS)
$(B).nmpack: $(B).seamgraph.h5 $(B).atlas.h5 $(B).pack.opts
	$(NMCOMPILE) -q stage pack $(B).seamgraph.h5 $(B).atlas.h5 -o $@ $(PACK_OPTS)

.PRECIOUS: $(B).%.opts $(B).%.h5

clean:
	rm -rf build
