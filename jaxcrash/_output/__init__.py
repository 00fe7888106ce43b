"""Everything the package writes to disk or prints as data: atomic files, output folders and
their lock (`atomic`), text formats (`formats`: strict JSON, CSV cells, Markdown tables) and
the versions a run records (`versions`)."""

from jaxcrash._output.atomic import LOCK_NAME as LOCK_NAME
from jaxcrash._output.atomic import IncompleteRunError as IncompleteRunError
from jaxcrash._output.atomic import OutputError as OutputError
from jaxcrash._output.atomic import OutputLock as OutputLock
from jaxcrash._output.atomic import atomic_open as atomic_open
from jaxcrash._output.atomic import atomic_path as atomic_path
from jaxcrash._output.atomic import atomic_write_bytes as atomic_write_bytes
from jaxcrash._output.atomic import atomic_write_csv as atomic_write_csv
from jaxcrash._output.atomic import atomic_write_json as atomic_write_json
from jaxcrash._output.atomic import atomic_write_table as atomic_write_table
from jaxcrash._output.atomic import atomic_write_text as atomic_write_text
from jaxcrash._output.atomic import check_out_folder as check_out_folder
from jaxcrash._output.atomic import is_temporary as is_temporary
from jaxcrash._output.atomic import output_folder as output_folder
from jaxcrash._output.atomic import remove_if_empty as remove_if_empty
from jaxcrash._output.formats import csv_cell as csv_cell
from jaxcrash._output.formats import markdown_table as markdown_table
from jaxcrash._output.formats import strict as strict
from jaxcrash._output.formats import strict_dumps as strict_dumps
from jaxcrash._output.versions import versions as versions
